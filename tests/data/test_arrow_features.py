import json

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from tacvla.data.arrow_features import frames_table, from_arrow, hf_feature_schema, to_arrow

FEATURES = {
    "scalar": {"dtype": "float32", "shape": [1]},
    "vector": {"dtype": "float32", "shape": [5]},
    "matrix": {"dtype": "float32", "shape": [15, 8]},
    "cube": {"dtype": "int64", "shape": [2, 3, 4]},
}


@pytest.mark.parametrize("key", list(FEATURES))
def test_parquet_round_trip_is_exact(tmp_path, key):
    feature = FEATURES[key]
    rng = np.random.default_rng(0)
    shape = (7,) if feature["shape"] == [1] else (7, *feature["shape"])
    values = (rng.standard_normal(shape) * 100).astype(feature["dtype"])
    pq.write_table(pa.table({key: to_arrow(values, feature)}), tmp_path / "t.parquet")
    np.testing.assert_array_equal(
        from_arrow(pq.read_table(tmp_path / "t.parquet")[key], feature), values
    )


def test_arrow_types_are_those_of_hf_datasets():
    assert pa.types.is_fixed_size_list(to_arrow(np.zeros((2, 5)), FEATURES["vector"]).type)
    matrix = to_arrow(np.zeros((2, 15, 8)), FEATURES["matrix"])
    assert matrix.type.extension_name == "datasets.features.features.Array2DExtensionType"
    assert matrix.type.__arrow_ext_serialize__() == b'[[15, 8], "float32"]'
    assert hf_feature_schema(FEATURES["cube"])["_type"] == "Array3D"


def test_plain_nested_lists_are_read_too():
    values = np.arange(2 * 15 * 8, dtype=np.float32).reshape(2, 15, 8)
    column = pa.array(values.tolist())  # what pandas or from_pydict would write
    np.testing.assert_array_equal(from_arrow(column, FEATURES["matrix"]), values)


def test_wrong_shape_is_reported():
    column = pa.array(np.zeros((2, 4)).tolist())
    with pytest.raises(ValueError, match=r"shape \(5,\)"):
        from_arrow(column, FEATURES["vector"])


def test_frames_table_skips_videos_and_records_the_hf_schema():
    features = {**FEATURES, "camera": {"dtype": "video", "shape": [4, 4, 3]}}
    columns = {key: np.zeros((3, *f["shape"])) for key, f in FEATURES.items()}
    columns["scalar"] = np.zeros(3)
    table = frames_table(columns, features)
    assert table.column_names == list(FEATURES)
    hf = json.loads(table.schema.metadata[b"huggingface"])["info"]["features"]
    assert hf["scalar"] == {"dtype": "float32", "_type": "Value"}
    with pytest.raises(KeyError, match="vector"):
        frames_table({k: v for k, v in columns.items() if k != "vector"}, features)
