#!/usr/bin/env python3
"""How often a ground-truth item is found, by how much of it is visible and by its size.

For every non-crowd instance of the chosen difficulty, the best mask IoU of any detection of its SKU
in its image (any score: the detections' own cut applies), then the share of instances found at
IoU 0.5 and 0.75, per visible-fraction bucket (annotations' `visible_fraction`: `synth` and the
shared dev set write it) and per area bucket. On a set with `query_category_ids` (the dev set) only
the asked SKUs' instances count, as its scorer does. Then, for the loose best matches (IoU 0.2-0.75),
where their masks' extra pixels lie (on other items of the same SKU, of other SKUs, or on neither)
and how much of the item they miss, as shares of the items' area.

usage: scripts/visibility_recall.py DATA_DIR RESULTS_JSON [--difficulty hard]
"""
import argparse
import collections
import json

import numpy as np
from pycocotools import mask as mu

VISIBLE = [(0.0, 0.5), (0.5, 0.8), (0.8, 1.01)]
AREA = [(0, 2000), (2000, 4000), (4000, 8000), (8000, 10**9)]


def rle_of(seg, h, w):
    if isinstance(seg, list):
        return mu.merge(mu.frPyObjects(seg, h, w))
    if isinstance(seg["counts"], list):
        return mu.frPyObjects(seg, h, w)
    return seg


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("results")
    ap.add_argument("--difficulty", default="hard")
    a = ap.parse_args()
    coco = json.load(open(f"{a.data}/annotations.json"))
    ids = {c["name"]: c["id"] for c in coco["categories"]}
    dets = collections.defaultdict(list)
    for d in json.load(open(a.results)):
        cid = d.get("category_id") or ids[d["sku_id"]]
        dets[(d["image_id"], cid)].append(d["segmentation"])
    images = {i["id"]: i for i in coco["images"]}
    by_image = collections.defaultdict(list)
    for g in coco["annotations"]:
        im = images[g["image_id"]]
        by_image[g["image_id"]].append((g, rle_of(g["segmentation"], im["height"], im["width"])))
    rows = []
    excess = collections.Counter()
    for g in coco["annotations"]:
        im = images[g["image_id"]]
        if im.get("difficulty", "all") != a.difficulty or g.get("iscrowd"):
            continue
        asked = im.get("query_category_ids")
        if asked is not None and g["category_id"] not in asked:
            continue
        found = dets.get((g["image_id"], g["category_id"]), [])
        gt = rle_of(g["segmentation"], im["height"], im["width"])
        ious = mu.iou(found, [gt], [0]).ravel() if found else np.zeros(0)
        best = float(ious.max()) if found else 0.0
        cover = size = float("nan")
        if found:
            j = int(ious.argmax())
            size = mu.area(found[j]) / g["area"]
            cover = mu.area(mu.merge([found[j], gt], intersect=True)) / g["area"]
        rows.append((g.get("visible_fraction", float("nan")), g["area"], best, size, cover))
        if 0.2 < best < 0.75:
            pred = mu.decode(found[int(ious.argmax())]).astype(bool)
            item = mu.decode(gt).astype(bool)
            same = np.zeros_like(item)
            other = np.zeros_like(item)
            for h, r2 in by_image[g["image_id"]]:
                if h["id"] != g["id"]:
                    m = mu.decode(r2).astype(bool)
                    if h["category_id"] == g["category_id"]:
                        same |= m
                    else:
                        other |= m
            extra = pred & ~item
            excess.update(item=item.sum(), same=(extra & same).sum(),
                          other=(extra & other & ~same).sum(),
                          neither=(extra & ~same & ~other).sum(), missed=(item & ~pred).sum())
    r = np.array(rows)
    print(f"{a.results}: {len(r)} {a.difficulty} instances, found at IoU 0.5 / 0.75")

    def table(col, buckets, label):
        for lo, hi in buckets:
            s = (r[:, col] >= lo) & (r[:, col] < hi)
            if s.any():
                print(f"  {label} {lo:g}-{hi:g}: {s.sum():4d} ({s.mean():.0%})  "
                      f"{(r[s, 2] >= 0.5).mean():.2f} / {(r[s, 2] >= 0.75).mean():.2f}")

    table(0, VISIBLE, "visible")
    table(1, AREA, "area px")
    print(f"  all: {(r[:, 2] >= 0.5).mean():.2f} / {(r[:, 2] >= 0.75).mean():.2f}")
    buried = (r[:, 0] < 0.5) & (r[:, 2] >= 0.1) & (r[:, 2] < 0.5)
    if buried.any():
        print(f"  under half visible with a best match at IoU 0.1-0.5: {buried.sum()}; that mask is "
              f"{np.median(r[buried, 3]):.2f}x the visible area and covers "
              f"{np.median(r[buried, 4]):.2f} of it (medians)")
    if excess["item"]:
        share = {k: excess[k] / excess["item"] for k in ("same", "other", "neither", "missed")}
        print("  loose best matches (IoU 0.2-0.75), of the items' area: extra on the same SKU's items "
              f"{share['same']:.2f}, on other SKUs' {share['other']:.2f}, on neither "
              f"{share['neither']:.2f}; missed {share['missed']:.2f}")


if __name__ == "__main__":
    main()
