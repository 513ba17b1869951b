#!/usr/bin/env python3
"""Pixel occupancy measured offline on an `eval --detections` run, for several decays at once.

Each detection's occupancy is the mean, over its mask's pixels, of the best score of a higher-scored
detection of the same image (any SKU) covering the pixel; its score becomes score x exp(-decay x
occupancy), and detections that fall under --cut are dropped, as the service drops them
(`src/inference/occupancy.rs` does the same; for decay D this gives the figures of
`skupatch eval --occupancy-decay D` on a run made with `--cross-sku-factor 1`). Run it on detections
made with the arbitration on to see the two together.

usage: scripts/occupancy_sweep.py DATA_DIR DETECTIONS_JSON [--decays 0,2,3,4] [--cut 0.05]
Prints mask mAP50 easy / hard (mAP75 easy / hard; hard mAP50:95) per decay.
"""
import argparse
import collections
import contextlib
import io
import json

import numpy as np
from pycocotools import mask as mu
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval


def occupancies(dets):
    by_img = collections.defaultdict(list)
    for i, d in enumerate(dets):
        by_img[d["image_id"]].append(i)
    occ = np.zeros(len(dets))
    for idx in by_img.values():
        idx.sort(key=lambda i: -dets[i]["score"])
        h, w = dets[idx[0]]["segmentation"]["size"]
        best = np.zeros((h, w), np.float32)
        k = 0
        while k < len(idx):
            # Equal scores do not weigh on each other.
            group = [i for i in idx[k:] if dets[i]["score"] == dets[idx[k]]["score"]]
            masks = [mu.decode(dets[i]["segmentation"]).astype(bool) for i in group]
            for i, m in zip(group, masks):
                occ[i] = best[m].sum() / max(m.sum(), 1)
            for i, m in zip(group, masks):
                np.maximum(best, np.where(m, dets[i]["score"], 0), out=best)
            k += len(group)
    return occ


def ap(gt, dets, image_ids):
    with contextlib.redirect_stdout(io.StringIO()):
        if not dets:
            return 0.0, 0.0, 0.0
        ev = COCOeval(gt, gt.loadRes(dets), "segm")
        ev.params.imgIds = image_ids
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    return ev.stats[1], ev.stats[2], ev.stats[0]


def main():
    ap_ = argparse.ArgumentParser()
    ap_.add_argument("data")
    ap_.add_argument("detections")
    ap_.add_argument("--decays", default="0,2,3,4")
    ap_.add_argument("--cut", type=float, default=0.05)
    a = ap_.parse_args()
    with contextlib.redirect_stdout(io.StringIO()):
        gt = COCO(f"{a.data}/annotations.json")
    dets = json.load(open(a.detections))
    seen = {d["image_id"] for d in dets}
    subsets = {
        s: [i["id"] for i in gt.dataset["images"] if i.get("difficulty") == s and i["id"] in seen]
        for s in ("easy", "hard")
    }
    occ = occupancies(dets)
    scores = np.array([d["score"] for d in dets])
    for decay in [float(x) for x in a.decays.split(",")]:
        new = scores * np.exp(-decay * occ)
        kept = [dict(d, score=float(s)) for d, s in zip(dets, new) if s >= a.cut]
        (e50, e75, _), (h50, h75, h5095) = (ap(gt, kept, subsets[s]) for s in ("easy", "hard"))
        print(f"decay {decay:g}: {e50:.3f} / {h50:.3f} ({e75:.3f} / {h75:.3f}; {h5095:.3f})", flush=True)


if __name__ == "__main__":
    main()
