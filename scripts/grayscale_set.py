#!/usr/bin/env python3
"""A monochrome copy of a data set in the project's layout (scenes and patches as a grayscale camera
would see them, luma kept in three channels), to measure how a checkpoint degrades without colour:

  python3 scripts/grayscale_set.py ../shared/devset/skupatch_dev_v1 /tmp/dev_gray

For measurement only: the copy of the shared dev set must never be trained on.
"""
import os
import shutil
import sys

from PIL import Image


def main(src, dst):
    if os.path.exists(dst):
        shutil.rmtree(dst)
    for root, _, files in os.walk(src):
        out = os.path.join(dst, os.path.relpath(root, src))
        os.makedirs(out, exist_ok=True)
        for f in files:
            a, b = os.path.join(root, f), os.path.join(out, f)
            if f.lower().endswith((".png", ".jpg", ".jpeg")) and f != "contact_sheet.png":
                Image.open(a).convert("L").convert("RGB").save(b)
            elif f != "contact_sheet.png":
                shutil.copy(a, b)


if __name__ == "__main__":
    main(*sys.argv[1:3])
