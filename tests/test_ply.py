"""Gaussian-map PLY files: the 3DGS layout viewers read, the round trip, refusing bad files."""
from __future__ import annotations

import numpy as np
import pytest

from gs_core.ply import SH_C0, VERTEX_DTYPE, PlyError, read_gaussians, write_gaussians

LAYOUT = ["x", "y", "z", "nx", "ny", "nz", "f_dc_0", "f_dc_1", "f_dc_2", "opacity",
          "scale_0", "scale_1", "scale_2", "rot_0", "rot_1", "rot_2", "rot_3",
          "anchor_frame", "anchor_time"]


def _arrays(n=50, seed=0):
    rng = np.random.default_rng(seed)
    return {
        "means": rng.normal(size=(n, 3)).astype(np.float32),
        "log_scales": rng.uniform(-6, -1, n).astype(np.float32),
        "colors": rng.uniform(0, 1, (n, 3)).astype(np.float32),
        "opacity_logits": rng.normal(size=n).astype(np.float32),
        "anchor_frame": rng.integers(0, 5000, n),
        "anchor_time": 1.7e9 + rng.uniform(0, 100, n),
    }


def _write(path, arrays):
    write_gaussians(path, **arrays)
    return path


def _header(path) -> list[str]:
    data = path.read_bytes()
    return data[: data.index(b"end_header\n")].decode("ascii").splitlines()


def test_round_trip(tmp_path):
    arrays = _arrays()
    loaded = read_gaussians(_write(tmp_path / "map.ply", arrays))
    for name, values in arrays.items():
        np.testing.assert_allclose(loaded[name], values, rtol=1e-6, atol=1e-6, err_msg=name)
    assert loaded["anchor_frame"].dtype == np.int64
    np.testing.assert_array_equal(loaded["anchor_time"], arrays["anchor_time"])  # full float64


def test_empty_map_round_trip(tmp_path):
    loaded = read_gaussians(_write(tmp_path / "empty.ply", _arrays(0)))
    assert loaded["means"].shape == (0, 3) and loaded["anchor_time"].shape == (0,)


def test_file_is_in_the_standard_3dgs_layout(tmp_path):
    arrays = _arrays(3)
    path = _write(tmp_path / "map.ply", arrays)
    header = _header(path)
    assert header[:2] == ["ply", "format binary_little_endian 1.0"]
    assert "element vertex 3" in header
    properties = [line.split() for line in header if line.startswith("property")]
    assert [p[2] for p in properties] == LAYOUT
    assert all(p[1] == "float" for p in properties[:17])
    vertices = np.frombuffer(path.read_bytes()[len("\n".join(header)) + len("\nend_header\n"):],
                             dtype=VERTEX_DTYPE)
    np.testing.assert_allclose(0.5 + SH_C0 * vertices["f_dc_0"], arrays["colors"][:, 0], atol=1e-6)
    np.testing.assert_allclose(vertices["scale_1"], arrays["log_scales"])
    np.testing.assert_array_equal(vertices["rot_0"], 1.0)
    assert not vertices["rot_1"].any() and not vertices["nx"].any()


def _expect_refusal(path, match):
    with pytest.raises(PlyError, match=match) as info:
        read_gaussians(path)
    assert str(path) in str(info.value)


def test_refuses_a_file_that_is_not_ply(tmp_path):
    path = tmp_path / "junk.ply"
    path.write_bytes(b"hello world\n" * 10)
    _expect_refusal(path, "not a PLY")


def test_refuses_a_header_without_end(tmp_path):
    path = tmp_path / "open.ply"
    path.write_bytes(b"ply\nformat binary_little_endian 1.0\nelement vertex 1\n")
    _expect_refusal(path, "end_header")


def test_refuses_ascii_and_big_endian(tmp_path):
    good = _write(tmp_path / "good.ply", _arrays(2)).read_bytes()
    for fmt in (b"ascii 1.0", b"binary_big_endian 1.0"):
        path = tmp_path / "fmt.ply"
        path.write_bytes(good.replace(b"binary_little_endian 1.0", fmt))
        _expect_refusal(path, "binary_little_endian")


@pytest.mark.parametrize("edit", ["drop", "swap", "retype", "extra_element"])
def test_refuses_a_wrong_property_list(tmp_path, edit):
    good = _write(tmp_path / "good.ply", _arrays(2)).read_bytes()
    if edit == "drop":
        bad = good.replace(b"property float nz\n", b"")
    elif edit == "swap":
        bad = good.replace(b"property float x\nproperty float y\n", b"property float y\nproperty float x\n")
    elif edit == "retype":
        bad = good.replace(b"property double anchor_time", b"property float anchor_time")
    else:
        bad = good.replace(b"end_header\n", b"element face 0\nproperty list uchar int vertex_indices\nend_header\n")
    path = tmp_path / f"{edit}.ply"
    path.write_bytes(bad)
    _expect_refusal(path, "properties|unexpected header line")


def test_refuses_truncated_data(tmp_path):
    path = _write(tmp_path / "cut.ply", _arrays(20))
    path.write_bytes(path.read_bytes()[:-7])
    _expect_refusal(path, "truncated")


def test_refuses_trailing_data(tmp_path):
    path = _write(tmp_path / "long.ply", _arrays(20))
    path.write_bytes(path.read_bytes() + b"\0" * 9)
    _expect_refusal(path, "after the 20 declared vertices")


def test_refuses_an_absurd_vertex_count(tmp_path):
    path = _write(tmp_path / "huge.ply", _arrays(4))
    path.write_bytes(path.read_bytes().replace(b"element vertex 4", b"element vertex 400000000000"))
    _expect_refusal(path, "declares 400000000000 vertices")


def test_refuses_anisotropic_scales(tmp_path):
    arrays = _arrays(4)
    path = _write(tmp_path / "aniso.ply", arrays)
    data = bytearray(path.read_bytes())
    header_len = data.index(b"end_header\n") + len(b"end_header\n")
    vertices = np.frombuffer(bytes(data[header_len:]), dtype=VERTEX_DTYPE).copy()
    vertices["scale_2"] += 0.5
    path.write_bytes(bytes(data[:header_len]) + vertices.tobytes())
    _expect_refusal(path, "isotropic")


def test_missing_file_names_the_path(tmp_path):
    _expect_refusal(tmp_path / "nowhere.ply", "cannot read")


@pytest.mark.parametrize("field,value", [("x", np.nan), ("opacity", np.inf), ("anchor_time", -np.inf),
                                         ("scale_0", np.nan)])
def test_refuses_nan_and_infinite_values(tmp_path, field, value):
    arrays = _arrays(4)
    path = _write(tmp_path / "nan.ply", arrays)
    data = bytearray(path.read_bytes())
    header_len = data.index(b"end_header\n") + len(b"end_header\n")
    vertices = np.frombuffer(bytes(data[header_len:]), dtype=VERTEX_DTYPE).copy()
    for name in (("scale_0", "scale_1", "scale_2") if field == "scale_0" else (field,)):
        vertices[name][2] = value
    path.write_bytes(bytes(data[:header_len]) + vertices.tobytes())
    _expect_refusal(path, "NaN or infinite")
