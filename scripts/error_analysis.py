#!/usr/bin/env python3
"""Where the false positives of an `eval --detections` run go (easy/hard split by image difficulty).

Each detection with score >= --min-score is put in one bucket, by its best mask IoU:
  hit         IoU >= 0.5 with an instance of the asked SKU
  loose       0.1 <= IoU < 0.5 with the asked SKU (right item, poor mask)
  distractor  IoU >= 0.5 with an instance of another SKU (identity error)
  crowd       mostly on a crowd (hidden) region of the asked SKU
  background  none of these
Also prints the recall at IoU 0.5 of the asked SKU's visible instances, and for the visible instances no
detection of their SKU hits at IoU 0.5, how close the best one came (mask IoU) and how big they are: a
miss at IoU 0.3-0.5 is a mask problem (merged neighbours, an occluder kept), one under 0.1 a detection
problem.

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
    misses(anns, dets, diff, a.min_score, imgs_seen)


def misses(anns, dets, diff, min_score, imgs_seen):
    by_key = collections.defaultdict(list)
    for d in dets:
        if d["score"] >= min_score:
            by_key[(d["image_id"], d["category_id"])].append(d["segmentation"])
    best = collections.defaultdict(list)  # level -> [(best IoU, area)]
    for image_id in imgs_seen:
        for g in anns[image_id]:
            if g["iscrowd"]:
                continue
            segs = by_key.get((image_id, g["category_id"]), [])
            iou = max(mu.iou(segs, [g["segmentation"]], [0])[:, 0]) if segs else 0.0
            best[diff[image_id]].append((float(iou), g["area"]))
    for lvl in sorted(best):
        rows = best[lvl]
        missed = [r for r in rows if r[0] < 0.5]
        bands = collections.Counter(
            "0.3-0.5" if r[0] >= 0.3 else "0.1-0.3" if r[0] >= 0.1 else "<0.1" for r in missed)
        by_area = []
        for lo, hi in ((0, 4000), (4000, 8000), (8000, float("inf"))):
            sub = [r for r in rows if lo <= r[1] < hi]
            if sub:
                m = sum(r[0] < 0.5 for r in sub)
                by_area.append(f"area {lo}-{hi if hi != float('inf') else ''} px {m}/{len(sub)}")
        print(f"{lvl}: {len(missed)} of {len(rows)} visible never hit at IoU 0.5; best IoU "
              + ", ".join(f"{k} {bands[k]}" for k in ("0.3-0.5", "0.1-0.3", "<0.1"))
              + "; " + ", ".join(by_area))


if __name__ == "__main__":
    main()
