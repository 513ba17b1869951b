#!/usr/bin/env python3
"""Reference COCO evaluation with pycocotools, to check `skupatch::eval` against.

Usage: cocoeval_ref.py GT.json DETS.json {segm,bbox} [IMAGE_IDS...]

Runs COCOeval (useCats=1, default params; only imgIds restricted when IMAGE_IDS are given) and prints
one JSON line: {"map": stats[0], "map50": stats[1], "map75": stats[2], "ar100": stats[8]}.
pycocotools' own progress output goes to stderr so stdout stays parseable.
"""

import contextlib
import json
import sys


def main(argv):
    if len(argv) < 4 or argv[3] not in ("segm", "bbox"):
        print(__doc__, file=sys.stderr)
        return 2
    try:
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval
    except ImportError as e:
        print(f"pycocotools is not installed ({e}): pip install pycocotools", file=sys.stderr)
        return 3
    gt_path, dets_path, iou_type = argv[1], argv[2], argv[3]
    image_ids = [int(x) for x in argv[4:]]
    with contextlib.redirect_stdout(sys.stderr):
        gt = COCO(gt_path)
        with open(dets_path) as f:
            dets = json.load(f)
        # loadRes cannot take an empty list (it reads anns[0]); an empty COCO result set is valid here.
        dt = gt.loadRes(dets) if dets else COCO()
        if not dets:
            dt.dataset = {"images": gt.dataset["images"], "categories": gt.dataset["categories"],
                          "annotations": []}
            dt.createIndex()
        ev = COCOeval(gt, dt, iou_type)
        if image_ids:
            ev.params.imgIds = image_ids
        ev.evaluate()
        ev.accumulate()
        ev.summarize()
    s = ev.stats
    print(json.dumps({"map": s[0], "map50": s[1], "map75": s[2], "ar100": s[8]}))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv))
