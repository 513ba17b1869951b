#!/usr/bin/env python3
"""Measures local-feature verification as a re-scoring step after the network (issue 22), offline.

For every detection (score >= 0.05) of a COCO results file, SIFT keypoints of the grey scene inside the
detection's mask (dilated by 4 px) are matched to each of its SKU's patches (Lowe's ratio test), a
homography is fitted with RANSAC (5 px), and the best patch's inlier count n re-scores the detection:
score x ((1 - a) + a x min(1, max(0, n - 4) / N)). Prints mask / box mAP for a grid of (N, a), scored
with ../shared/devset/evaluate.py (images without `query_category_ids` are asked for the SKUs present).

usage: scripts/local_feature_rescore.py DATA_DIR RESULTS.json [--feature sift|orb]
Environment: HALF=1 searches scenes and patches at half size (SIFT without its initial doubling),
HALF_SCENE=1 / HALF_PATCH=1 only the scenes / only the patches.
needs: pip install opencv-python-headless pycocotools numpy
"""
import argparse
import collections
import contextlib
import io
import json
import os
import sys

import cv2
import numpy as np
from pycocotools import mask as mu

sys.path.insert(0, os.path.join(os.path.dirname(__file__), "..", "..", "shared", "devset"))
import evaluate as devset_eval  # noqa: E402


HALF = os.environ.get("HALF") == "1"


def features(detector, path, scene=False):
    grey = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    half = HALF or os.environ.get("HALF_SCENE" if scene else "HALF_PATCH") == "1"
    if half:  # emulates SIFT without its initial 2x upsampling
        grey = cv2.resize(grey, (grey.shape[1] // 2, grey.shape[0] // 2), interpolation=cv2.INTER_AREA)
    kps, desc = detector.detectAndCompute(grey, None)
    pts = np.array([k.pt for k in kps], np.float32).reshape(-1, 2)
    return (pts * 2 if half else pts), desc


def inlier_counts(data, dets, feature, ratio=0.8):
    coco = json.load(open(f"{data}/annotations.json"))
    names = {c["id"]: c["name"] for c in coco["categories"]}
    images = {i["id"]: i for i in coco["images"]}
    detector = cv2.SIFT_create() if feature == "sift" else cv2.ORB_create(nfeatures=2000)
    matcher = cv2.BFMatcher(cv2.NORM_L2 if feature == "sift" else cv2.NORM_HAMMING)
    patch_cache = {}

    def patches(name):
        if name not in patch_cache:
            d = f"{data}/patches/{name}"
            patch_cache[name] = [features(detector, f"{d}/{f}") for f in sorted(os.listdir(d))]
        return patch_cache[name]

    by_image = collections.defaultdict(list)
    for i, d in enumerate(dets):
        by_image[d["image_id"]].append(i)
    counts = [0] * len(dets)
    for image_id, idx in by_image.items():
        im = images[image_id]
        pts, desc = features(detector, f"{data}/images/{os.path.basename(im['file_name'])}", scene=True)
        if desc is None:
            continue
        xi = np.clip(pts[:, 0].astype(int), 0, im["width"] - 1)
        yi = np.clip(pts[:, 1].astype(int), 0, im["height"] - 1)
        for i in idx:
            m = cv2.dilate(mu.decode(dets[i]["segmentation"]), np.ones((9, 9), np.uint8))
            inside = np.nonzero(m[yi, xi])[0]
            if len(inside) < 4:
                continue
            for ppts, pdesc in patches(names[dets[i]["category_id"]]):
                if pdesc is None or len(pdesc) < 2:
                    continue
                good = [p[0] for p in matcher.knnMatch(desc[inside], pdesc, k=2)
                        if len(p) == 2 and p[0].distance < ratio * p[1].distance]
                if len(good) < 4:
                    continue
                src = ppts[[g.trainIdx for g in good]]
                dst = pts[inside][[g.queryIdx for g in good]]
                _, inl = cv2.findHomography(src, dst, cv2.RANSAC, 5.0)
                if inl is not None:
                    counts[i] = max(counts[i], int(inl.sum()))
    return counts


def with_queries(data):
    """A copy of the annotations that asks each image for the SKUs present in it, if they lack queries."""
    gt = json.load(open(f"{data}/annotations.json"))
    if "query_category_ids" in gt["images"][0]:
        return data
    present = collections.defaultdict(set)
    for g in gt["annotations"]:
        present[g["image_id"]].add(g["category_id"])
    for im in gt["images"]:
        im["query_category_ids"] = sorted(present[im["id"]])
        im["query_skus"] = im["query_category_ids"]
    out = f"/tmp/local_feature_rescore_{os.path.basename(os.path.abspath(data))}"
    os.makedirs(out, exist_ok=True)
    json.dump(gt, open(f"{out}/annotations.json", "w"))
    return out


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("results")
    ap.add_argument("--feature", choices=("sift", "orb"), default="sift")
    a = ap.parse_args()
    dets = [d for d in json.load(open(a.results)) if d["score"] >= 0.05]
    counts = inlier_counts(a.data, dets, a.feature)
    print(f"inliers per detection, percentiles 25/50/75/90: {np.percentile(counts, [25, 50, 75, 90])}")
    gt_dir = with_queries(a.data)
    grid = [(None, 0.0)] + [(n, w) for n in (8, 16, 32) for w in (0.3, 0.5, 0.7)]
    for n, w in grid:
        scored = [dict(d, score=d["score"] * ((1 - w) + w * min(1.0, max(0, c - 4) / n)) if n else d["score"])
                  for d, c in zip(dets, counts)]
        with contextlib.redirect_stdout(io.StringIO()):
            m = devset_eval.evaluate(gt_dir, scored, verbose=False)["metrics"]
        label = "network's scores" if n is None else f"N {n:2d}, a {w}"
        print(f"{label:18s} easy mask mAP50 {m['easy']['segm']['mAP50']:.3f} mAP75 {m['easy']['segm']['mAP75']:.3f} | "
              f"hard mAP50 {m['hard']['segm']['mAP50']:.3f} mAP75 {m['hard']['segm']['mAP75']:.3f} "
              f"50:95 {m['hard']['segm']['mAP50:95']:.3f} box mAP75 {m['hard']['bbox']['mAP75']:.3f}")


if __name__ == "__main__":
    main()
