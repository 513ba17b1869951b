#!/usr/bin/env python3
"""Which item each detection lands on: the asked SKU, its recoloured sibling, another SKU, or none.

For every detection at or above --min-score, the ground-truth item it overlaps best (mask IoU) in its
image; at IoU >= 0.5 it counts as a hit (the asked SKU), a sibling (a hue-rotated look-alike listed in
the set's skus.json `siblings`), the same family's other face, or another SKU; below, "no item >= 0.5".
Counts per difficulty. Sets without skus.json (ours) only tell hits from other SKUs.

usage: scripts/identity_confusions.py DATA_DIR RESULTS_JSON [--min-score 0.149]
"""
import argparse
import collections
import json
import os
import sys

from pycocotools import mask as mu

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from visibility_recall import rle_of  # noqa: E402


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("data")
    ap.add_argument("results")
    ap.add_argument("--min-score", type=float, default=0.149)
    a = ap.parse_args()
    coco = json.load(open(f"{a.data}/annotations.json"))
    sib, fam = {}, {}
    if os.path.exists(f"{a.data}/skus.json"):
        for c in json.load(open(f"{a.data}/skus.json")).get("catalog", []):
            sib[c["sku_id"]] = set(c.get("siblings", []))
            fam[c["sku_id"]] = c.get("family")
    ids = {c["name"]: c["id"] for c in coco["categories"]}
    names = {v: k for k, v in ids.items()}
    images = {i["id"]: i for i in coco["images"]}
    items = collections.defaultdict(list)
    for g in coco["annotations"]:
        im = images[g["image_id"]]
        items[g["image_id"]].append((g, rle_of(g["segmentation"], im["height"], im["width"])))
    counts = collections.Counter()
    for d in json.load(open(a.results)):
        if d["score"] < a.min_score or not items[d["image_id"]]:
            continue
        diff = images[d["image_id"]].get("difficulty", "all")
        asked = d.get("sku_id") or names[d["category_id"]]
        here = items[d["image_id"]]
        ious = mu.iou([d["segmentation"]], [r for _, r in here], [0] * len(here))[0]
        j = max(range(len(here)), key=lambda k: ious[k])
        if ious[j] < 0.5:
            counts[(diff, "no item >= 0.5")] += 1
            continue
        other = names[here[j][0]["category_id"]]
        if other == asked:
            kind = "hit"
        elif other in sib.get(asked, ()):
            kind = "sibling (recoloured)"
        elif fam.get(asked) is not None and fam.get(other) == fam.get(asked):
            kind = "same family, other face"
        else:
            kind = "other SKU"
        counts[(diff, kind)] += 1
    for k in sorted(counts):
        print(f"{k[0]:5s} {k[1]:24s} {counts[k]}")


if __name__ == "__main__":
    main()
