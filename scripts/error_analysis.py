#!/usr/bin/env python3
"""Where the false positives of an `eval --detections` run go (easy/hard split by image difficulty).

Each detection with score >= --min-score is put in one bucket, by its best mask IoU:
  hit         IoU >= 0.5 with an instance of the asked SKU
  loose       0.1 <= IoU < 0.5 with the asked SKU (right item, poor mask)
  distractor  IoU >= 0.5 with an instance of another SKU (identity error)
  crowd       mostly on a crowd (hidden) region of the asked SKU
  background  none of these
Also prints the recall at IoU 0.5 of the asked SKU's visible instances.

usage: scripts/error_analysis.py DATA_DIR DETECTIONS_JSON [--min-score 0.2]
"""
import argparse
import collections
import json

from pycocotools import mask as mu


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("detections")
    ap.add_argument("--min-score", type=float, default=0.2)
    a = ap.parse_args()
    coco = json.load(open(f"{a.data}/annotations.json"))
    dets = json.load(open(a.detections))
    diff = {i["id"]: i.get("difficulty", "all") for i in coco["images"]}
    anns = collections.defaultdict(list)
    for g in coco["annotations"]:
        anns[g["image_id"]].append(g)
    imgs_seen = {d["image_id"] for d in dets}
    buckets = collections.defaultdict(collections.Counter)
    found = collections.defaultdict(set)
    for d in dets:
        if d["score"] < a.min_score:
            continue
        gts = anns[d["image_id"]]
        if not gts:
            continue
        ious = mu.iou([d["segmentation"]], [g["segmentation"] for g in gts], [0] * len(gts))[0]
        same = [(iou, g) for iou, g in zip(ious, gts) if g["category_id"] == d["category_id"]]
        other = [iou for iou, g in zip(ious, gts) if g["category_id"] != d["category_id"]]
        best_same = max(same, key=lambda t: t[0], default=(0.0, None))
        lvl = diff[d["image_id"]]
        if best_same[0] >= 0.5 and best_same[1]["iscrowd"] == 0:
            kind = "hit"
            found[lvl].add(best_same[1]["id"])
        elif best_same[1] is not None and best_same[1]["iscrowd"] and best_same[0] >= 0.1:
            kind = "crowd"
        elif best_same[0] >= 0.1:
            kind = "loose"
        elif max(other, default=0.0) >= 0.5:
            kind = "distractor"
        else:
            kind = "background"
        buckets[lvl][kind] += 1
    for lvl in sorted(buckets):
        n = sum(buckets[lvl].values())
        vis = [g for i in imgs_seen if diff[i] == lvl for g in anns[i] if g["iscrowd"] == 0]
        shares = ", ".join(f"{k} {v / n:.0%}" for k, v in buckets[lvl].most_common())
        print(f"{lvl}: {n} detections >= {a.min_score}: {shares}; "
              f"recall@0.5 {len(found[lvl]) / max(len(vis), 1):.2f} of {len(vis)} visible")


if __name__ == "__main__":
    main()
