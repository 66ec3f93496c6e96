"""How LeRobot v3 lays out each feature in its frame parquet files, without `datasets`.

LeRobot writes frames through Hugging Face `datasets`, which maps a feature's shape to an
Arrow type and records its own schema under the parquet metadata key `huggingface`:

| LeRobot feature shape | `datasets` feature | Arrow type in the file                        |
|-----------------------|--------------------|-----------------------------------------------|
| (1,)                  | Value              | scalar (`float32`, `int64`, ...)              |
| (N,)                  | List(length=N)     | `fixed_size_list<element: T>[N]`              |
| (A, B[, C...])        | Array2D..Array5D   | extension `datasets.features.features.ArrayND |
|                       |                    | ExtensionType` over nested `list<list<T>>`    |

Video features are not in the parquet at all. We write exactly these types so `datasets`
(and therefore LeRobot) loads our files with the right features, and we read them back with
plain pyarrow, where an unregistered extension type arrives as its nested-list storage.
"""

from __future__ import annotations

import json
from typing import Any

import numpy as np
import pyarrow as pa

# The per-frame bookkeeping columns LeRobot adds to every dataset (lerobot.utils.constants).
DEFAULT_FEATURES: dict[str, dict[str, Any]] = {
    "timestamp": {"dtype": "float32", "shape": [1], "names": None},
    "frame_index": {"dtype": "int64", "shape": [1], "names": None},
    "episode_index": {"dtype": "int64", "shape": [1], "names": None},
    "index": {"dtype": "int64", "shape": [1], "names": None},
    "task_index": {"dtype": "int64", "shape": [1], "names": None},
}

_HF_EXTENSION_NAME = "datasets.features.features.Array{}DExtensionType"


class _HFArrayType(pa.ExtensionType):
    """Writes the same extension name and metadata as `datasets.ArrayND` (2 <= N <= 5)."""

    def __init__(self, shape: tuple[int, ...], dtype: str):
        self.shape, self.dtype_name = tuple(shape), dtype
        storage = pa.from_numpy_dtype(np.dtype(dtype))
        for _ in shape[1:]:
            storage = pa.list_(storage)
        super().__init__(pa.list_(storage), _HF_EXTENSION_NAME.format(len(shape)))

    def __arrow_ext_serialize__(self) -> bytes:
        # `datasets` serializes (shape, dtype) with json.dumps defaults: '[[15, 8], "float32"]'
        return json.dumps((list(self.shape), self.dtype_name)).encode()

    @classmethod
    def __arrow_ext_deserialize__(cls, storage_type, serialized):
        shape, dtype = json.loads(serialized)
        return cls(tuple(shape), dtype)


def is_stored_in_parquet(feature: dict[str, Any]) -> bool:
    return feature["dtype"] not in ("video", "image")


def hf_feature_schema(feature: dict[str, Any]) -> dict[str, Any]:
    """The `datasets` JSON description of one feature (for the `huggingface` metadata)."""
    shape, dtype = list(feature["shape"]), feature["dtype"]
    if shape == [1]:
        return {"dtype": dtype, "_type": "Value"}
    if len(shape) == 1:
        return {"feature": {"dtype": dtype, "_type": "Value"}, "length": shape[0], "_type": "List"}
    if 2 <= len(shape) <= 5:
        return {"shape": shape, "dtype": dtype, "_type": f"Array{len(shape)}D"}
    raise ValueError(f"LeRobot stores features of rank 1-5 in parquet, got shape {shape}")


def to_arrow(values: np.ndarray, feature: dict[str, Any]) -> pa.Array:
    """(T, *shape) numpy values -> the Arrow array LeRobot's parquet holds for `feature`."""
    shape, dtype = tuple(feature["shape"]), np.dtype(feature["dtype"])
    values = np.ascontiguousarray(values, dtype=dtype)
    if shape == (1,):
        return pa.array(values.reshape(len(values)))
    flat = pa.array(values.reshape(-1))
    if len(shape) == 1:
        return pa.FixedSizeListArray.from_arrays(flat, shape[0])
    # Nested variable-size lists with regular offsets, innermost dimension first.
    storage: pa.Array = flat
    for size in reversed(shape):
        offsets = pa.array(np.arange(len(storage) // size + 1, dtype=np.int32) * size)
        storage = pa.ListArray.from_arrays(offsets, storage)
    ext_type = _HFArrayType(shape, feature["dtype"])
    return pa.ExtensionArray.from_storage(ext_type, storage)


def from_arrow(column: pa.ChunkedArray | pa.Array, feature: dict[str, Any]) -> np.ndarray:
    """A parquet column of `feature` -> numpy (T, *shape); (T,) for shape (1,) as LeRobot does.

    Accepts every layout above, registered extension type or not, and also plain nested
    lists (what pandas or `pa.Table.from_pydict` write for the same data)."""
    shape, dtype = tuple(feature["shape"]), np.dtype(feature["dtype"])
    array = column.combine_chunks() if isinstance(column, pa.ChunkedArray) else column
    if isinstance(array, pa.ExtensionArray):
        array = array.storage
    num_frames = len(array)
    while pa.types.is_list(array.type) or pa.types.is_fixed_size_list(array.type):
        array = array.flatten()
    values = array.to_numpy(zero_copy_only=False).astype(dtype, copy=False)
    expected = num_frames * int(np.prod(shape))
    if values.size != expected:
        raise ValueError(
            f"parquet column of shape {shape} holds {values.size} values for {num_frames} "
            f"frames, expected {expected}"
        )
    return values.reshape(num_frames) if shape == (1,) else values.reshape(num_frames, *shape)


def frames_table(columns: dict[str, np.ndarray], features: dict[str, dict[str, Any]]) -> pa.Table:
    """A frame table in `features` order, carrying the `huggingface` schema metadata."""
    names = [key for key, ft in features.items() if is_stored_in_parquet(ft)]
    missing = [key for key in names if key not in columns]
    if missing:
        raise KeyError(f"frame columns missing for features {missing}")
    arrays = [to_arrow(columns[key], features[key]) for key in names]
    hf_features = {key: hf_feature_schema(features[key]) for key in names}
    metadata = {"huggingface": json.dumps({"info": {"features": hf_features}})}
    return pa.Table.from_arrays(arrays, names=names).replace_schema_metadata(metadata)
