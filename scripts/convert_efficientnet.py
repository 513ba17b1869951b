#!/usr/bin/env python3
"""Convert a legacy (non-zip) PyTorch .pth state dict to safetensors (f32), without torch or numpy.

Usage: convert_efficientnet.py IN.pth OUT.safetensors

Legacy layout (torch.serialization._legacy_load): pickles of magic number, protocol version and sys
info; the pickled state dict (tensors reference storages by persistent id); the pickled list of storage
keys; then for each key, in that order, an int64 element count followed by the storage's raw bytes.
Tensors may be strided views (this checkpoint was converted from TF and keeps HWIO strides), so each
one is gathered into a contiguous row-major copy. Integer tensors (`num_batches_tracked`) are dropped:
the network never reads them.
"""

import collections
import json
import pickle
import struct
import sys
from array import array

LEGACY_MAGIC = 0x1950A86A20F9469CFC6C

# Storage class name -> (element size in bytes, array typecode, is float).
STORAGE_TYPES = {
    "FloatStorage": (4, "f", True),
    "DoubleStorage": (8, "d", True),
    "LongStorage": (8, "q", False),
    "IntStorage": (4, "i", False),
    "ShortStorage": (2, "h", False),
    "CharStorage": (1, "b", False),
    "ByteStorage": (1, "B", False),
    "BoolStorage": (1, "B", False),
}


class StorageType:
    def __init__(self, name):
        if name not in STORAGE_TYPES:
            raise ValueError(f"unsupported storage type torch.{name}")
        self.name = name
        self.elem_size, self.typecode, self.is_float = STORAGE_TYPES[name]


class Storage:
    def __init__(self, stype, key, numel):
        self.stype = stype
        self.key = key
        self.numel = numel
        self.data = None  # array, filled after the pickled object is read


class TensorRef:
    def __init__(self, storage, offset, size, stride):
        self.storage = storage
        self.offset = offset
        self.size = tuple(size)
        self.stride = tuple(stride)


def rebuild_tensor_v2(storage, storage_offset, size, stride, requires_grad=False, hooks=None, *rest):
    return TensorRef(storage, storage_offset, size, stride)


class Unpickler(pickle.Unpickler):
    def __init__(self, f):
        super().__init__(f)
        self.storages = {}

    def find_class(self, module, name):
        if module == "collections" and name == "OrderedDict":
            return collections.OrderedDict
        if module == "torch._utils" and name == "_rebuild_tensor_v2":
            return rebuild_tensor_v2
        if module == "torch" and name.endswith("Storage"):
            return StorageType(name)
        raise pickle.UnpicklingError(f"refusing to load {module}.{name}")

    def persistent_load(self, pid):
        if not isinstance(pid, tuple) or not pid or pid[0] != "storage":
            raise pickle.UnpicklingError(f"unexpected persistent id {pid!r}")
        _, stype, key, _location, numel, view_metadata = pid
        if view_metadata is not None:
            raise pickle.UnpicklingError("storage views are not supported")
        if key not in self.storages:
            self.storages[key] = Storage(stype, key, numel)
        return self.storages[key]


def load_legacy(path):
    with open(path, "rb") as f:
        magic = pickle.load(f)
        if magic != LEGACY_MAGIC:
            raise ValueError(f"{path}: not a legacy PyTorch file (magic {magic!r})")
        pickle.load(f)  # protocol version
        sys_info = pickle.load(f)
        if not sys_info.get("little_endian", True):
            raise ValueError("big-endian checkpoints are not supported")
        up = Unpickler(f)
        obj = up.load()
        keys = pickle.load(f)
        for key in keys:
            st = up.storages[key]
            (count,) = struct.unpack("<q", f.read(8))
            if count != st.numel:
                raise ValueError(f"storage {key}: header says {count} elements, pickle says {st.numel}")
            raw = f.read(count * st.stype.elem_size)
            if len(raw) != count * st.stype.elem_size:
                raise ValueError(f"storage {key}: truncated file")
            st.data = array(st.stype.typecode, raw)
        if f.read(1):
            raise ValueError("trailing bytes after the last storage")
    if not isinstance(obj, dict):
        raise ValueError("checkpoint is not a state dict")
    return obj


def contiguous_f32(t):
    """Row-major f32 bytes of a strided tensor."""
    idx = [t.offset]
    for n, s in zip(t.size, t.stride):
        idx = [i + k * s for i in idx for k in range(n)]
    src = t.storage.data
    return array("f", (float(src[i]) for i in idx)).tobytes()


def write_safetensors(path, tensors):
    header = {}
    offset = 0
    for name, (shape, data) in tensors.items():
        header[name] = {"dtype": "F32", "shape": list(shape), "data_offsets": [offset, offset + len(data)]}
        offset += len(data)
    header_bytes = json.dumps(header, separators=(",", ":")).encode()
    header_bytes += b" " * ((8 - len(header_bytes) % 8) % 8)  # align the data to 8 bytes
    with open(path, "wb") as f:
        f.write(struct.pack("<Q", len(header_bytes)))
        f.write(header_bytes)
        for _, data in tensors.values():
            f.write(data)


def main():
    if len(sys.argv) != 3:
        print(__doc__, file=sys.stderr)
        return 2
    src, dst = sys.argv[1], sys.argv[2]
    state = load_legacy(src)
    out = collections.OrderedDict()
    dropped = []
    for name, t in state.items():
        if not isinstance(t, TensorRef):
            raise ValueError(f"{name}: not a tensor")
        if not t.storage.stype.is_float:
            dropped.append(name)
            continue
        out[name] = (t.size, contiguous_f32(t))
    write_safetensors(dst, out)
    n_params = sum(len(d) // 4 for _, d in out.values())
    print(f"converted {len(out)} tensors ({n_params} f32 values) to {dst}; dropped {len(dropped)} integer tensors")
    return 0


if __name__ == "__main__":
    sys.exit(main())
