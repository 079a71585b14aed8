"""The uncompressed .npz the library writes, read back memory-mapped."""

import zipfile

import numpy as np
import pytest

from trajectory_lib.core.fileio import load_npz_mapped, save_npz_atomic


def test_mapped_arrays_equal_what_np_load_reads(tmp_path):
    rng = np.random.default_rng(0)
    arrays = {"points": rng.normal(size=(1000, 3)), "mask": rng.random(1000) > 0.5,
              "stroke": rng.integers(-1, 9, 1000).astype(np.int16), "key_id": np.array(["a", "bcd", ""]),
              "fortran": np.asfortranarray(rng.normal(size=(4, 5))), "empty": np.zeros((0, 3)),
              "config_json": np.array('{"x": 1}')}
    path = save_npz_atomic(tmp_path / "a.npz", arrays)
    mapped = load_npz_mapped(path)
    assert set(mapped) == set(arrays)
    with np.load(path) as ref:
        for name in arrays:
            assert mapped[name].dtype == ref[name].dtype and mapped[name].shape == ref[name].shape
            assert np.array_equal(mapped[name], ref[name]), name
    assert isinstance(mapped["points"], np.memmap)
    assert np.array_equal(mapped["points"][500:510], arrays["points"][500:510])
    assert str(mapped["config_json"]) == '{"x": 1}'
    with pytest.raises(ValueError):  # read-only: the file cannot be changed through it
        mapped["points"][0, 0] = 1.0


def test_a_compressed_npz_is_refused_not_misread(tmp_path):
    np.savez_compressed(tmp_path / "c.npz", x=np.arange(100))
    with zipfile.ZipFile(tmp_path / "c.npz") as zf:
        assert zf.infolist()[0].compress_type == zipfile.ZIP_DEFLATED
    with pytest.raises(ValueError, match="compressed"):
        load_npz_mapped(tmp_path / "c.npz")
