#!/usr/bin/env python3
"""Prototype of non-overlapping masks, on a COCO results file (the dev set's client writes one).

Each image's detections are taken best score first; each keeps only the pixels that no higher-scored
detection with score >= S_MIN has kept. A detection left with less than KEEP_FRAC of its own mask is
kept as it was (a duplicate, not an occlusion) or, with mode `drop`, dropped. Boxes follow the masks.

usage: scripts/non_overlap_masks.py RESULTS.json OUT.json S_MIN KEEP_FRAC [keep|drop]
  then: python3 ../shared/devset/evaluate.py --data ../shared/devset/skupatch_dev_v1 --results OUT.json
"""
import json, sys, numpy as np
from pycocotools import mask as M
from collections import defaultdict
res = json.load(open(sys.argv[1])); out = sys.argv[2]
s_min = float(sys.argv[3]); keep_frac = float(sys.argv[4]); mode = sys.argv[5] if len(sys.argv) > 5 else 'keep'
by = defaultdict(list)
for r in res: by[r['image_id']].append(r)
new = []
for im, ds in by.items():
    ds.sort(key=lambda r: -r['score'])
    taken = None
    for r in ds:
        m = M.decode(r['segmentation']).astype(bool)
        a = m.sum()
        if taken is None: taken = np.zeros_like(m)
        kept = m & ~taken
        frac = kept.sum() / max(a, 1)
        r2 = dict(r)
        if frac >= keep_frac and kept.sum() > 0:
            rle = M.encode(np.asfortranarray(kept.astype(np.uint8))); rle['counts'] = rle['counts'].decode()
            r2['segmentation'] = rle
            x, y, w, h = M.toBbox(rle); r2['bbox'] = [float(x), float(y), float(w), float(h)]
            if r['score'] >= s_min: taken |= kept
        elif mode == 'drop' and frac < keep_frac:
            continue
        new.append(r2)
json.dump(new, open(out, 'w'))
