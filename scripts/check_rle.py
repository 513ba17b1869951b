#!/usr/bin/env python3
"""Cross-check skupatch's COCO RLE against pycocotools.

Usage: python3 scripts/check_rle.py FILE

FILE is JSON written by tests/rle_pycocotools.rs:
  {"masks": [{"name", "height", "width", "bits" (row-major '0'/'1' string), "counts" (our compressed
              string), "raw_counts" (our uncompressed runs), "area", "bbox"}],
   "ious":  [{"a", "b" (indices into masks), "crowd", "iou"}]}
For each mask: pycocotools.mask.decode of our string must equal the raw mask; pycocotools.mask.encode of
the raw mask must give our exact string; our uncompressed runs must compress to the same string; area and
toBbox must agree. Each IoU must agree with pycocotools.mask.iou. Exit status 1 on any mismatch.
"""
import json
import sys

try:
    import numpy as np
    from pycocotools import mask as mask_utils
except ImportError as e:  # the Rust test turns this into a clear failure
    print(f"pycocotools missing ({e}); install with: pip install pycocotools", file=sys.stderr)
    sys.exit(3)


def main(path):
    with open(path) as f:
        data = json.load(f)
    errors = []
    ours = []
    for m in data["masks"]:
        name, h, w = m["name"], m["height"], m["width"]
        raw = np.frombuffer(m["bits"].encode(), dtype=np.uint8) - ord("0")
        raw = raw.reshape(h, w)
        rle = {"size": [h, w], "counts": m["counts"].encode()}
        ours.append(rle)
        decoded = mask_utils.decode(rle)
        if decoded.shape != (h, w) or not np.array_equal(decoded, raw):
            bad = int((decoded != raw).sum()) if decoded.shape == (h, w) else -1
            errors.append(f"{name}: decode differs from the raw mask ({bad} pixels)")
        theirs = mask_utils.encode(np.asfortranarray(raw))
        if theirs["counts"].decode() != m["counts"]:
            errors.append(f"{name}: encode gives {theirs['counts'][:60]!r}, ours {m['counts'][:60]!r}")
        from_raw = mask_utils.frPyObjects({"size": [h, w], "counts": m["raw_counts"]}, h, w)
        if from_raw["counts"].decode() != m["counts"]:
            errors.append(f"{name}: our raw counts compress to {from_raw['counts'][:60]!r}")
        area = int(mask_utils.area(rle))
        if area != m["area"]:
            errors.append(f"{name}: area {area}, ours {m['area']}")
        bbox = [float(v) for v in mask_utils.toBbox(rle)]
        if bbox != [float(v) for v in m["bbox"]]:
            errors.append(f"{name}: toBbox {bbox}, ours {m['bbox']}")
    for case in data["ious"]:
        a, b, crowd = case["a"], case["b"], case["crowd"]
        want = float(mask_utils.iou([ours[a]], [ours[b]], [int(crowd)])[0][0])
        if abs(want - case["iou"]) > 1e-9:
            names = (data["masks"][a]["name"], data["masks"][b]["name"])
            errors.append(f"iou{names} crowd={crowd}: pycocotools {want}, ours {case['iou']}")
    for e in errors[:50]:
        print("MISMATCH", e)
    print(f"checked {len(data['masks'])} masks and {len(data['ious'])} IoUs: {len(errors)} mismatches")
    return 1 if errors else 0


if __name__ == "__main__":
    if len(sys.argv) != 2:
        print(__doc__, file=sys.stderr)
        sys.exit(2)
    sys.exit(main(sys.argv[1]))
