#!/usr/bin/env python3
"""Why a returned box misses IoU 0.75 when its mask reaches it, and whether a box trimmed from the mask
would do better. Works on a COCO results file (`skupatch eval --detections DIR`, or the dev set's client).

usage:
  box_gap.py trim DATA_DIR RESULTS.json [F1,F2,...]
      box mAP50 / mAP75 per subset with each detection's box re-taken from its mask, first untrimmed
      (what the service returns), then dropping rows and columns holding under F x the fullest one's
      pixels. DATA_DIR with `query_category_ids` (the dev set) is scored by its own evaluate.py.
  box_gap.py gap DATA_DIR RESULTS.json
      hard items whose best mask (any score) reaches IoU 0.75: how many boxes miss 0.75, the box's area
      against the true one's, how often the true visible region is in several parts, the share of it
      the mask misses.
"""
import contextlib
import json
import os
import sys
from collections import deque

import numpy as np
from pycocotools import mask as M
from pycocotools.coco import COCO
from pycocotools.cocoeval import COCOeval

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from visibility_recall import rle_of  # noqa: E402

# The dev set's scorer, for data laid out as the dev set (its copies under /tmp too).
DEVSET = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..", "..", "shared", "devset")


def load(data, results):
    gt = json.load(open(os.path.join(data, "annotations.json")))
    dets = json.load(open(results))
    if isinstance(dets, dict):
        dets = dets.get("results", dets.get("detections", []))
    return gt, dets


def trimmed_box(m, frac):
    """xywh of the rows / columns of `m` holding more than `frac` x the fullest one's pixels."""
    rows, cols = m.sum(1), m.sum(0)
    if rows.sum() == 0:
        return None
    ys = np.nonzero(rows > frac * rows.max())[0]
    xs = np.nonzero(cols > frac * cols.max())[0]
    return [float(xs[0]), float(ys[0]), float(xs[-1] - xs[0] + 1), float(ys[-1] - ys[0] + 1)]


def box_scores(data, gt, dets):
    """{subset: (box mAP50, box mAP75)} for easy and hard."""
    if "query_category_ids" in gt["images"][0]:
        sys.path.insert(0, DEVSET)
        import evaluate

        m = evaluate.evaluate(data, dets, verbose=False)["metrics"]
        return {k: (m[k]["bbox"]["mAP50"], m[k]["bbox"]["mAP75"]) for k in ("easy", "hard")}
    out = {}
    with contextlib.redirect_stdout(sys.stderr):
        coco = COCO(os.path.join(data, "annotations.json"))
        dt = coco.loadRes([{k: v for k, v in d.items() if k != "segmentation"} for d in dets])
        for sub in ("easy", "hard"):
            ids = {i["id"] for i in gt["images"] if i.get("difficulty") == sub}
            ev = COCOeval(coco, dt, "bbox")
            ev.params.imgIds = sorted(ids)
            ev.params.catIds = sorted({a["category_id"] for a in gt["annotations"] if a["image_id"] in ids})
            ev.evaluate()
            ev.accumulate()
            ev.summarize()
            out[sub] = (ev.stats[1], ev.stats[2])
    return out


def trim(data, results, fracs):
    gt, dets = load(data, results)
    masks = [M.decode(d["segmentation"]) for d in dets]
    for frac in [0.0] + fracs:
        new, agree = [], []
        for d, m in zip(dets, masks):
            b = trimmed_box(m, frac)
            if b is not None:
                new.append(dict(d, bbox=b))
                agree.append(M.iou([b], [d["bbox"]], [0])[0][0])
        s = box_scores(data, gt, new)
        name = "mask's box" if frac == 0 else f"trim {frac:g}"
        print(f"| {name} | {s['easy'][0]:.3f} / {s['hard'][0]:.3f} | {s['easy'][1]:.3f} / {s['hard'][1]:.3f} "
              f"| {np.median(agree):.3f} |", flush=True)


def parts(m):
    """Sizes of the 8-connected parts of a binary mask, largest first."""
    todo = set(zip(*map(np.ndarray.tolist, np.nonzero(m))))
    sizes = []
    while todo:
        q = deque([todo.pop()])
        n = 0
        while q:
            y, x = q.popleft()
            n += 1
            for p in ((y + dy, x + dx) for dy in (-1, 0, 1) for dx in (-1, 0, 1)):
                if p in todo:
                    todo.remove(p)
                    q.append(p)
        sizes.append(n)
    return sorted(sizes, reverse=True)


def gap(data, results):
    gt, dets = load(data, results)
    images = {i["id"]: i for i in gt["images"]}
    by = {}
    for d in dets:
        by.setdefault((d["image_id"], d["category_id"]), []).append(d)
    rows = []
    for a in gt["annotations"]:
        im = images[a["image_id"]]
        asked = im.get("query_category_ids")
        if im.get("difficulty") != "hard" or a["iscrowd"] or (asked and a["category_id"] not in asked):
            continue
        cands = by.get((a["image_id"], a["category_id"]), [])
        if not cands:
            continue
        g = rle_of(a["segmentation"], im["height"], im["width"])
        ious = M.iou([d["segmentation"] for d in cands], [g], [0])[:, 0]
        k = int(np.argmax(ious))
        if ious[k] < 0.75:
            continue
        d = cands[k]
        gm, dm = M.decode(g), M.decode(d["segmentation"])
        box_iou = M.iou([d["bbox"]], [a["bbox"]], [0])[0][0]
        area_ratio = d["bbox"][2] * d["bbox"][3] / (a["bbox"][2] * a["bbox"][3])
        split = sum(1 for s in parts(gm) if s > 20) > 1
        missed = (gm & (1 - dm)).sum() / gm.sum()
        rows.append((box_iou < 0.75, area_ratio, split, missed))
    r = np.array(rows, dtype=float)
    print(f"hard items with a mask at IoU >= 0.75: {len(r)}")
    for flag, name in ((1.0, "box under 0.75"), (0.0, "box at 0.75 or more")):
        s = r[r[:, 0] == flag]
        if len(s):
            print(f"| {name} | {len(s)} | {np.median(s[:, 1]):.2f} | {s[:, 2].mean():.2f} | {np.median(s[:, 3]):.3f} |")


def main(argv):
    if len(argv) < 4 or argv[1] not in ("trim", "gap"):
        print(__doc__, file=sys.stderr)
        return 2
    if argv[1] == "trim":
        fracs = [float(x) for x in argv[4].split(",")] if len(argv) > 4 else [0.05, 0.1]
        print("| box | box mAP50 easy / hard | box mAP75 easy / hard | median IoU with the mask's box |")
        print("| --- | --- | --- | --- |")
        trim(argv[2], argv[3], fracs)
    else:
        print("| hard items, mask IoU >= 0.75 | n | box area / true box area (median) | true region in several parts | share of it the mask misses (median) |")
        print("| --- | --- | --- | --- | --- |")
        gap(argv[2], argv[3])
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
