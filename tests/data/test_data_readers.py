"""Readers and writers on tiny files written here: every format round-trips exactly, malformed files raise
ValueError naming the file."""

from __future__ import annotations

import io
import math
import struct

import numpy as np
import plyfile
import pypcd4
import pytest
from hypothesis import given
from hypothesis import strategies as st

from model_core.data.cloud import PointCloud, count_lines
from model_core.data.formats import load_points
from model_core.data.kitti import (
    KittiObject,
    kitti_frame_objects,
    read_float32_bin,
    read_kitti_calib,
    read_kitti_calib_matrices,
    read_kitti_labels,
    read_kitti_plane,
    read_nuscenes_bin,
    read_velodyne_bin,
)
from model_core.data.pcd import declared_points, pcd_bytes, read_pcd, write_pcd
from model_core.data.pcn import iter_pcn_cars, read_index, read_pcn_car
from model_core.data.ply import declared_vertices, ply_bytes, read_ply, read_ply_mesh, write_ply
from model_core.data.scannet import read_scan2cad_boxes, read_votenet_scene
from model_core.geometry.boxes import Box3D, KittiCalib, box_to_kitti_label


@pytest.fixture
def cloud() -> tuple[np.ndarray, np.ndarray]:
    rng = np.random.default_rng(0)
    # Mixed magnitudes: fixed-point text formats would lose the small ones.
    points = (rng.normal(size=(50, 3)) * np.array([1e-6, 1.0, 1e4])).astype(np.float32)
    colors = rng.integers(0, 256, size=(50, 3)).astype(np.uint8)
    return points, colors


# --- PLY ---


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("byte_order", ["<", ">"])
def test_ply_round_trip(tmp_path, cloud, binary, byte_order):
    points, colors = cloud
    label = np.arange(50, dtype=np.uint16)
    path = tmp_path / "c.ply"
    write_ply(path, points, colors, binary=binary, extra={"label": label}, byte_order=byte_order)
    header = path.read_bytes()[:60]
    assert (b"ascii" in header) == (not binary)
    for source in (path, str(path), path.read_bytes(), io.BytesIO(path.read_bytes())):
        result = read_ply(source)
        assert isinstance(result, PointCloud)
        assert result.points.dtype == np.float32 and np.array_equal(result.points, points)
        assert result.colors.dtype == np.uint8 and np.array_equal(result.colors, colors)
        assert np.array_equal(result.extra["label"], label)


def test_ply_big_endian_written_by_plyfile(tmp_path, cloud):
    points, _ = cloud
    vertex = np.empty(len(points), dtype=[("x", ">f4"), ("y", ">f4"), ("z", ">f4"), ("intensity", ">f8")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    vertex["intensity"] = np.linspace(0, 1, len(points))
    path = tmp_path / "big.ply"
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")], byte_order=">").write(str(path))
    assert b"binary_big_endian" in path.read_bytes()[:40]
    result = read_ply(path)
    assert np.array_equal(result.points, points)
    assert result.colors is None
    assert np.array_equal(result.extra["intensity"], np.linspace(0, 1, len(points)))


def test_ply_bytes_equals_written_file(tmp_path, cloud):
    points, colors = cloud
    write_ply(tmp_path / "a.ply", points, colors)
    assert ply_bytes(points, colors) == (tmp_path / "a.ply").read_bytes()


def test_ply_float_colours_scaled():
    vertex = np.zeros(
        2, dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("red", "f4"), ("green", "f4"), ("blue", "f4")]
    )
    vertex["red"] = [0.0, 1.0]
    vertex["blue"] = [0.5, 0.2]
    buffer = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex")]).write(buffer)
    assert read_ply(buffer.getvalue()).colors.tolist() == [[0, 0, 128], [255, 0, 51]]


@pytest.mark.parametrize("binary", [True, False])
def test_ply_mesh_round_trip(tmp_path, binary):
    vertices = np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]], dtype=np.float32)
    faces = np.array([[0, 1, 2], [0, 1, 3], [0, 2, 3], [1, 2, 3]])
    write_ply(tmp_path / "m.ply", vertices, binary=binary, faces=faces)
    mesh_vertices, mesh_faces = read_ply_mesh(tmp_path / "m.ply")
    assert np.array_equal(mesh_vertices.points, vertices)
    assert np.array_equal(mesh_faces, faces) and mesh_faces.dtype == np.int64
    assert np.array_equal(read_ply(tmp_path / "m.ply").points, vertices)  # faces ignored


def test_ply_mesh_quads_are_fan_triangulated():
    text = (
        b"ply\nformat ascii 1.0\nelement vertex 4\nproperty float x\nproperty float y\nproperty float z\n"
        b"element face 1\nproperty list uchar int vertex_indices\nend_header\n"
        b"0 0 0\n1 0 0\n1 1 0\n0 1 0\n4 0 1 2 3\n"
    )
    _, faces = read_ply_mesh(text)
    assert faces.tolist() == [[0, 1, 2], [0, 2, 3]]


@pytest.mark.parametrize("index_type", [b"float", b"double"])
def test_ply_mesh_face_indices_that_are_not_integers_are_a_value_error(index_type):
    # "3 0 1 2.5" was read as the face (0, 1, 2)
    text = (
        b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
        b"element face 1\nproperty list uchar " + index_type + b" vertex_indices\nend_header\n"
        b"0 0 0\n1 0 0\n1 1 0\n3 0 1 2.5\n"
    )
    with pytest.raises(ValueError, match=r"m\.ply: PLY face indices are of type float\d+; expected integers"):
        read_ply_mesh(text, name="m.ply")


def _plyfile_bytes(vertex: np.ndarray, text: bool, byte_order: str = "<", first: list | None = None) -> bytes:
    elements = (first or []) + [plyfile.PlyElement.describe(vertex, "vertex")]
    stream = io.BytesIO()
    plyfile.PlyData(elements, text=text, byte_order=byte_order).write(stream)
    return stream.getvalue()


@pytest.mark.parametrize("text,byte_order", [(False, "<"), (False, ">"), (True, "=")])
def test_ply_fast_paths_agree_with_plyfiles_general_reader(cloud, text, byte_order):
    points, colors = cloud
    vertex = np.empty(len(points), dtype=[("x", "f4"), ("y", "f4"), ("z", "f4"), ("intensity", "f8"),
                                          ("red", "u1"), ("green", "u1"), ("blue", "u1"), ("ring", "i2")])
    for i, axis in enumerate("xyz"):
        vertex[axis] = points[:, i]
    for i, channel in enumerate(("red", "green", "blue")):
        vertex[channel] = colors[:, i]
    vertex["intensity"] = np.linspace(0, 1, len(points))
    vertex["ring"] = np.arange(len(points)) % 64
    data = _plyfile_bytes(vertex, text, byte_order)
    reference = plyfile.PlyData.read(io.BytesIO(data))["vertex"].data  # plyfile's value-by-value reader
    got = read_ply(data)
    assert np.array_equal(got.points, np.stack([reference[a] for a in "xyz"], axis=1))
    assert np.array_equal(got.colors, np.stack([reference[c] for c in ("red", "green", "blue")], axis=1))
    assert np.array_equal(got.extra["intensity"], reference["intensity"])
    assert np.array_equal(got.extra["ring"], reference["ring"]) and got.extra["ring"].dtype.kind == "i"
    assert declared_vertices(data) == len(points)


def test_ply_layouts_off_the_fast_paths(cloud):
    points, _ = cloud
    vertex = np.array([tuple(p) for p in points], dtype=[("x", "f4"), ("y", "f4"), ("z", "f4")])
    camera = plyfile.PlyElement.describe(np.array([(1.5,)], dtype=[("k", "f4")]), "camera")
    for text in (True, False):  # another element before the vertices
        assert np.array_equal(read_ply(_plyfile_bytes(vertex, text, first=[camera])).points, points)
    # A binary mesh with a quad: its lists are not of the mappable length 3, read the general way.
    face = np.array([([0, 1, 2, 3],), ([0, 1, 2],)], dtype=[("vertex_indices", "O")])
    stream = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(vertex[:4], "vertex"),
                     plyfile.PlyElement.describe(face, "face")], text=False).write(stream)
    _, faces = read_ply_mesh(stream.getvalue())
    assert faces.tolist() == [[0, 1, 2], [0, 2, 3], [0, 1, 2]]
    # An ASCII row numpy cannot parse falls to plyfile, whose error names the row.
    bad = b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n" \
          b"end_header\n0 0 0\n1 oops 0\n"
    with pytest.raises(ValueError, match=r"malformed PLY.*row 1"):
        read_ply(bad)
    short = bad.replace(b"1 oops 0\n", b"")  # one row of two
    with pytest.raises(ValueError, match="malformed PLY"):
        read_ply(short)


def test_ply_declared_vertices_from_the_header_alone():
    header = b"ply\nformat binary_little_endian 1.0\nelement vertex 1000000000\nproperty float x\nend_header\n"
    assert declared_vertices(header + b"\x00" * 12) == 1_000_000_000
    assert declared_vertices(b"ply\nformat ascii 1.0\nelement face 3\nend_header\n") is None  # no vertices
    assert declared_vertices(b"not a ply") is None and declared_vertices(b"ply\nno end of header") is None


def test_ply_truncated_binary_names_file(tmp_path, cloud):
    path = tmp_path / "cut.ply"
    path.write_bytes(ply_bytes(*cloud)[:-7])
    with pytest.raises(ValueError, match=r"cut\.ply.*malformed PLY"):
        read_ply(path)


def test_ply_bad_header_and_missing_xyz(tmp_path):
    path = tmp_path / "bad.ply"
    path.write_bytes(b"ply\nformat ascii 1.0\nelement vertex 1\nproperty float q\nend_header\n1\n")
    with pytest.raises(ValueError, match=r"bad\.ply.*lacks properties \['x', 'y', 'z'\]"):
        read_ply(path)
    with pytest.raises(ValueError, match=r"upload\.ply: not a PLY file"):
        read_ply(b"PCD whatever", name="upload.ply")
    with pytest.raises(ValueError, match=r"<bytes>: malformed PLY"):
        read_ply(b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nend_heade")


def test_ply_nan_raises_or_drops(cloud):
    points, colors = cloud
    points = points.copy()
    points[7, 1] = np.nan
    data = ply_bytes(points, colors)
    with pytest.raises(
        ValueError, match=r"nan\.ply: 1 of 50 points have non-finite coordinates \(first at index 7\)"
    ):
        read_ply(data, name="nan.ply")
    dropped = read_ply(data, nonfinite="drop")
    assert len(dropped.points) == 49 and np.array_equal(dropped.colors, np.delete(colors, 7, axis=0))


def test_write_ply_validates():
    with pytest.raises(ValueError, match=r"points: expected an \(N, 3\)"):
        ply_bytes(np.zeros((4, 2)))
    with pytest.raises(ValueError, match=r"colors: expected integer rgb"):
        ply_bytes(np.zeros((4, 3)), np.zeros((4, 3)))


# writers: bad arguments are ValueErrors naming them, never numpy's or plyfile's errors or a file that cannot be read
WRITERS = [pytest.param(ply_bytes, id="ply"), pytest.param(pcd_bytes, id="pcd")]


@pytest.mark.parametrize("write", WRITERS)
@pytest.mark.parametrize("colors", [np.full((4, 3), "a"), np.full((4, 3), 7, dtype=object), np.ones((4, 3), bool),
                                    np.zeros((4, 3)), np.zeros((4, 2), np.uint8)])
def test_writers_refuse_colours_that_are_not_integer_rgb(write, colors):
    with pytest.raises(ValueError, match=r"colors: expected integer rgb in 0-255 \(uint8\) of shape \(4, 3\)"):
        write(np.zeros((4, 3)), colors)


@pytest.mark.parametrize("write", WRITERS)
@pytest.mark.parametrize("dtype", [complex, bool, object])
def test_writers_refuse_points_that_are_not_real_numbers(write, dtype):
    with pytest.raises(ValueError, match=rf"points: expected an \(N, 3\) array of real numbers, got {np.dtype(dtype)}"):
        write(np.ones((4, 3), dtype=dtype))  # complex ones lost their imaginary part with only a ComplexWarning


@pytest.mark.parametrize("write", WRITERS)
@pytest.mark.parametrize("key", ["a b", "a\nDATA ascii", "", "1st", "é", 3])
def test_writers_refuse_extra_names_that_would_corrupt_the_header(write, key):
    with pytest.raises(ValueError, match=r"extra\[.*\]: expected a name of ASCII letters, digits and underscores"):
        write(np.zeros((4, 3)), extra={key: np.zeros(4, np.float32)})


@pytest.mark.parametrize("write", WRITERS)
@pytest.mark.parametrize("value", [np.full(4, 1, dtype=object), np.full(4, "a"), np.zeros(4, complex),
                                   np.zeros(4, bool), np.zeros(4, np.float16)])
def test_writers_refuse_extra_dtypes_they_cannot_store(write, value):
    with pytest.raises(ValueError, match=r"extra\['foo'\]: (expected a new \(4,\) numeric attribute|dtype float16 "
                                         r"cannot be stored in a P)"):
        write(np.zeros((4, 3)), extra={"foo": value})


def test_ply_writes_64_bit_integer_extras_as_32_bit_when_they_fit():
    points = np.zeros((3, 3), np.float32)
    label, big = np.array([0, 5, -7]), np.array([0, 1, 2**31], dtype=np.int64)
    unsigned = np.array([0, 1, 2**32 - 1], dtype=np.uint64)
    result = read_ply(ply_bytes(points, extra={"label": label, "unsigned": unsigned}))
    assert result.extra["label"].dtype == np.int32 and result.extra["label"].tolist() == [0, 5, -7]
    assert result.extra["unsigned"].dtype == np.uint32 and result.extra["unsigned"].tolist() == unsigned.tolist()
    with pytest.raises(ValueError, match=r"extra\['big'\]: values outside \[-2147483648, 2147483647\] cannot be "
                                         r"stored in a PLY"):
        ply_bytes(points, extra={"big": big})


@pytest.mark.parametrize("faces, match", [
    ([[0, 1, -2]], r"faces: vertex indices must lie in \[0, 4\), got -2\.\.1"),
    ([[0, 1, 4]], r"faces: vertex indices must lie in \[0, 4\), got 0\.\.4"),
    ([[0, 1, 2.5]], r"faces: expected an \(F, 3\) integer array, got float64 of shape \(1, 3\)"),
    ([[0, 1, 2, 3]], r"faces: expected an \(F, 3\) integer array, got int64 of shape \(1, 4\)"),
])
def test_write_ply_checks_faces(faces, match):
    with pytest.raises(ValueError, match=match):
        write_ply(io.BytesIO(), np.zeros((4, 3)), faces=faces)


# --- PCD ---


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_round_trip(tmp_path, cloud, encoding):
    points, colors = cloud
    extra = {"intensity": np.linspace(0, 1, 50, dtype=np.float32), "label": np.arange(50, dtype=np.uint16)}
    path = tmp_path / "c.pcd"
    write_pcd(path, points, colors, encoding=encoding, extra=extra)
    assert f"DATA {encoding}\n".encode() in path.read_bytes()
    for source in (path, path.read_bytes(), io.BytesIO(path.read_bytes())):
        result = read_pcd(source)
        assert result.points.dtype == np.float32 and np.array_equal(result.points, points)
        assert np.array_equal(result.colors, colors)
        for key, value in extra.items():
            assert result.extra[key].dtype == value.dtype and np.array_equal(result.extra[key], value)


def test_pcd_declared_points_from_the_header_alone(cloud):
    assert declared_points(pcd_bytes(cloud[0])) == len(cloud[0])
    header = b"VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 640\nHEIGHT 480\nDATA binary\n"
    assert declared_points(header) == 640 * 480  # no POINTS line: WIDTH x HEIGHT
    assert declared_points(b"no header here") is None and declared_points(header.replace(b"640", b"x")) is None


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
@pytest.mark.parametrize("n", [0, 1])
def test_pcd_empty_and_single_point(encoding, n):
    points = np.arange(3 * n, dtype=np.float32).reshape(n, 3)
    assert np.array_equal(read_pcd(pcd_bytes(points, encoding=encoding)).points, points)


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_written_by_pypcd4_reads_back(tmp_path, cloud, encoding):
    points, colors = cloud
    rgb = pypcd4.PointCloud.encode_rgb(colors)
    pc = pypcd4.PointCloud.from_points([*points.T, rgb], ("x", "y", "z", "rgb"), (np.float32,) * 4)
    pc.save(tmp_path / "p.pcd", encoding=pypcd4.Encoding(encoding))
    result = read_pcd(tmp_path / "p.pcd")
    if encoding == "ascii":  # pypcd4 writes fixed %.10f, which rounds; packed rgb floats become 0
        np.testing.assert_allclose(result.points, points, atol=1e-9, rtol=1e-6)
    else:
        assert np.array_equal(result.points, points) and np.array_equal(result.colors, colors)


def test_pcd_binary_compressed_is_lzf_structure_of_arrays(cloud):
    points, _ = cloud
    data = pcd_bytes(points, encoding="binary_compressed")
    body = data[data.index(b"DATA binary_compressed\n") + len("DATA binary_compressed\n") :]
    compressed, raw = struct.unpack("<II", body[:8])
    assert raw == points.size * 4 and compressed == len(body) - 8
    import lzf

    fields = np.frombuffer(lzf.decompress(body[8:], raw), dtype="<f4").reshape(
        3, -1
    )  # (3, N): x..., y..., z...
    assert np.array_equal(fields.T, points)


def test_pcd_organised_nan_dropped_by_default(cloud):
    points, _ = cloud
    points = points.copy()
    points[[3, 9]] = np.nan
    data = pcd_bytes(points, encoding="binary")
    assert len(read_pcd(data).points) == 48
    with pytest.raises(ValueError, match=r"n\.pcd: 2 of 50 points have non-finite"):
        read_pcd(data, name="n.pcd", nonfinite="raise")


@pytest.mark.parametrize("encoding", ["binary", "binary_compressed"])
def test_pcd_truncated_names_file(tmp_path, cloud, encoding):
    path = tmp_path / f"cut_{encoding}.pcd"
    path.write_bytes(pcd_bytes(cloud[0], encoding=encoding)[:-12])
    with pytest.raises(ValueError, match=rf"cut_{encoding}\.pcd"):
        read_pcd(path)


def test_pcd_truncated_by_whole_points(tmp_path, cloud):
    path = tmp_path / "short.pcd"
    path.write_bytes(pcd_bytes(cloud[0], encoding="binary")[:-24])  # exactly 2 points missing
    with pytest.raises(ValueError, match=r"short\.pcd: PCD header says POINTS 50, the data holds 48"):
        read_pcd(path)


def test_pcd_bad_headers(tmp_path):
    good = pcd_bytes(np.zeros((2, 3), dtype=np.float32), encoding="ascii")
    with pytest.raises(ValueError, match=r"x\.pcd: not a PCD file"):
        read_pcd(b"hello world", name="x.pcd")
    with pytest.raises(ValueError, match=r"x\.pcd: PCD header SIZE has 2 entries for 3 FIELDS"):
        read_pcd(good.replace(b"SIZE 4 4 4", b"SIZE 4 4"), name="x.pcd")
    with pytest.raises(ValueError, match=r"x\.pcd: PCD DATA 'zip'"):
        read_pcd(good.replace(b"DATA ascii", b"DATA zip"), name="x.pcd")
    with pytest.raises(ValueError, match=r"x\.pcd: PCD WIDTH x HEIGHT = 2 x 2 != POINTS 2"):
        read_pcd(good.replace(b"HEIGHT 1", b"HEIGHT 2"), name="x.pcd")
    no_xyz = good.replace(b"FIELDS x y z", b"FIELDS a b c")
    with pytest.raises(ValueError, match=r"x\.pcd: PCD has no fields \['x', 'y', 'z'\]"):
        read_pcd(no_xyz, name="x.pcd")
    with pytest.raises(ValueError, match=r"x\.pcd: malformed PCD"):
        read_pcd(good.replace(b"0 0 0\n0 0 0", b"0 0 0\n0 zero 0"), name="x.pcd")


def test_pcd_count_greater_than_one():
    header = (
        b"VERSION 0.7\nFIELDS x y z normal\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 3\nWIDTH 2\nHEIGHT 1\n"
        b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 2\nDATA binary\n"
    )
    values = np.arange(12, dtype="<f4").reshape(2, 6)
    result = read_pcd(header + values.tobytes())
    assert np.array_equal(result.points, values[:, :3]) and np.array_equal(
        result.extra["normal"], values[:, 3:]
    )


@pytest.mark.parametrize("encoding", ["ascii", "binary", "binary_compressed"])
def test_pcd_extra_dtypes_read_pcd_reads_are_written_and_read_back(encoding):
    extra = {dt: np.arange(4).astype(dt) for dt in ("i1", "u1", "i2", "u2", "i4", "u4", "i8", "u8", "f4", "f8")}
    result = read_pcd(pcd_bytes(np.ones((4, 3)), encoding=encoding, extra=extra))
    assert all(result.extra[k].dtype == v.dtype and np.array_equal(result.extra[k], v) for k, v in extra.items())


# --- KITTI and raw float32 scans ---

CALIB_TEXT = """P0: 7.07e+02 0 6.04e+02 0 0 7.07e+02 1.8e+02 0 0 0 1 0
P2: 7.07e+02 0 6.04e+02 4.5e+01 0 7.07e+02 1.8e+02 -3.4e-01 0 0 1 4.9e-03
R0_rect: 0.9999128 0.01009263 -0.008511932 -0.01012729 0.9999406 -0.004037671 0.008470675 0.004123522 0.9999556
Tr_velo_to_cam: 0.006927964 -0.9999722 -0.002757829 -0.02457729 -0.001162982 0.002749836 -0.9999955 -0.06127237 0.9999753 0.006931141 -0.001143899 -0.3321029
Tr_imu_to_velo: 1 0 0 -0.8 0 1 0 0.3 0 0 1 -0.8

"""  # noqa: E501


def test_velodyne_and_nuscenes_bins(tmp_path):
    scan = np.random.default_rng(1).normal(size=(20, 5)).astype(np.float32)
    (tmp_path / "a.bin").write_bytes(scan[:, :4].tobytes())
    (tmp_path / "b.pcd.bin").write_bytes(scan.tobytes())
    assert np.array_equal(read_velodyne_bin(tmp_path / "a.bin"), scan[:, :4])
    assert np.array_equal(read_nuscenes_bin(tmp_path / "b.pcd.bin"), scan)
    velo = load_points(tmp_path / "a.bin")
    assert np.array_equal(velo.points, scan[:, :3]) and np.array_equal(velo.extra["intensity"], scan[:, 3])
    nus = load_points(tmp_path / "b.pcd.bin")  # *.pcd.bin defaults to nuScenes' 5 columns
    assert np.array_equal(nus.extra["ring"], scan[:, 4])
    assert np.array_equal(load_points(scan[:, :3].tobytes(), "x.bin", columns=3).points, scan[:, :3])


def test_bin_truncated_and_nan(tmp_path):
    scan = np.ones((10, 4), dtype=np.float32)
    (tmp_path / "cut.bin").write_bytes(scan.tobytes()[:-2])
    with pytest.raises(ValueError, match=r"cut\.bin: 158 bytes is not a whole number of float32 rows of 4"):
        read_velodyne_bin(tmp_path / "cut.bin")
    scan[4, 2] = np.nan
    with pytest.raises(ValueError, match=r"nan\.bin: 1 of 10 points have non-finite coordinates \(first at index 4\)"):
        read_float32_bin(scan.tobytes(), 4, name="nan.bin")
    assert len(load_points(scan.tobytes(), "nan.bin", nonfinite="drop").points) == 9


def test_kitti_labels_round_trip(tmp_path):
    text = (
        "Car 0.00 0 1.85 387.63 181.54 423.81 203.12 1.67 1.87 3.69 -16.53 2.39 58.49 1.57\n"
        "DontCare -1 -1 -10 503.89 169.71 590.61 190.13 -1 -1 -1 -1000 -1000 -1000 -10\n\n"
        "Pedestrian 0.5 2 0.1 1 2 3 4 1.8 0.6 0.8 1 2 3 -0.2 0.93\n"
    )
    (tmp_path / "000001.txt").write_text(text)
    car, dontcare, person = read_kitti_labels(tmp_path / "000001.txt")
    assert isinstance(car, KittiObject) and car.type == "Car" and car.occluded == 0 and car.score is None
    assert np.array_equal(car.dims_hwl, [1.67, 1.87, 3.69]) and np.array_equal(
        car.location, [-16.53, 2.39, 58.49]
    )
    assert car.rotation_y == 1.57 and np.array_equal(car.bbox2d, [387.63, 181.54, 423.81, 203.12])
    assert dontcare.type == "DontCare"
    assert person.truncated == 0.5 and person.occluded == 2 and person.score == 0.93


def test_kitti_labels_malformed(tmp_path):
    (tmp_path / "bad.txt").write_text("Car 0 0 1.0 1 2 3 4 1 1 1 0 0 5\n")
    with pytest.raises(ValueError, match=r"bad\.txt: line 1: expected 15 or 16 values, got 14"):
        read_kitti_labels(tmp_path / "bad.txt")
    (tmp_path / "bad2.txt").write_text("Car 0 0 1.0 1 2 3 4 1 1 nan 0 0 5 1\n")
    with pytest.raises(ValueError, match=r"bad2\.txt: line 1: non-finite"):
        read_kitti_labels(tmp_path / "bad2.txt")


def test_kitti_calib(tmp_path):
    (tmp_path / "c.txt").write_text(CALIB_TEXT)
    calib = read_kitti_calib(tmp_path / "c.txt")
    assert isinstance(calib, KittiCalib)
    assert calib.R0_rect.shape == (3, 3) and calib.Tr_velo_to_cam.shape == (3, 4)
    assert calib.R0_rect[0, 0] == 0.9999128 and calib.Tr_velo_to_cam[2, 3] == -0.3321029
    matrices = read_kitti_calib_matrices(CALIB_TEXT.encode())
    assert matrices["P2"].shape == (3, 4) and matrices["P2"][0, 3] == 45.0
    assert read_kitti_calib(CALIB_TEXT.replace("R0_rect", "R_rect").encode()).R0_rect[1, 1] == 0.9999406
    with pytest.raises(ValueError, match=r"c2\.txt: calib has no Tr_velo_to_cam"):
        read_kitti_calib(CALIB_TEXT.replace("Tr_velo_to_cam", "Tr_other").encode(), name="c2.txt")
    with pytest.raises(ValueError, match=r"c3\.txt: R0_rect: expected 9 values, got 8"):
        read_kitti_calib(CALIB_TEXT.replace(" 0.9999556", "").encode(), name="c3.txt")


def test_kitti_plane():
    plane = read_kitti_plane(b"# Matrix\nWIDTH 4\nHEIGHT 1\n-7.05e-03 -9.99e-01 -1.98e-02 1.68e+00 \n")
    assert plane.tolist() == [-7.05e-03, -9.99e-01, -1.98e-02, 1.68]
    with pytest.raises(ValueError, match=r"p\.txt: the plane's normal \(a, b, c\) is zero"):  # was returned as is
        read_kitti_plane(b"0 0 0 1.68\n", name="p.txt")


def test_kitti_frame_objects_crops_points_in_box():
    calib = read_kitti_calib(CALIB_TEXT.encode())
    box = Box3D(center=np.array([10.0, 2.0, -0.9]), size=np.array([4.0, 1.8, 1.5]), yaw=0.3)
    label = box_to_kitti_label(box, calib)
    rng = np.random.default_rng(2)
    local = rng.uniform(-0.49, 0.49, size=(40, 3)) * box.size  # inside, box frame
    c, s = math.cos(box.yaw), math.sin(box.yaw)
    inside = local @ np.array([[c, s, 0], [-s, c, 0], [0, 0, 1]]) + box.center
    outside = rng.uniform(-30, 30, size=(200, 3)) + np.array([0, 0, 40.0])  # far above the box
    scan = np.hstack([np.vstack([inside, outside]), np.zeros((240, 1))]).astype(np.float32)
    obj = KittiObject("Car", 0.0, 0, 0.0, np.zeros(4), label.dims_hwl, label.location, label.rotation_y)
    person = obj._replace(type="Pedestrian")
    (result,) = kitti_frame_objects(scan, [obj, person], calib)
    found_obj, found_box, points = result
    assert (
        found_obj is obj
        and np.allclose(found_box.center, box.center)
        and math.isclose(found_box.yaw, box.yaw)
    )
    assert points.shape == (40, 3)
    assert len(kitti_frame_objects(scan, [obj, person], calib, classes=None)) == 2
    with pytest.raises(ValueError, match=r"velodyne: expected an \(N, C >= 3\) array"):
        kitti_frame_objects(scan[:, :2], [obj], calib)


def test_kitti_frame_objects_matches_whole_class_names_and_names_bad_arguments():
    calib = read_kitti_calib(CALIB_TEXT.encode())
    car = KittiObject("Car", 0.0, 0, 0.0, np.zeros(4), np.array([1.5, 1.6, 3.9]), np.array([0, 1.6, 10.0]), 0.0)
    ca = car._replace(type="Ca")
    scan = np.zeros((5, 4), np.float32)
    for classes in ("Car", ["Car"], {"Car"}, ("Car",)):  # a str is one name, never substrings of it
        assert [o.type for o, _, _ in kitti_frame_objects(scan, [car, ca], calib, classes=classes)] == ["Car"]
    for classes in (5, ["Car", 5]):
        with pytest.raises(ValueError, match=r"classes: expected label type names"):
            kitti_frame_objects(scan, [car], calib, classes=classes)
    for labels in (5, ["Car 0 0 0"]):
        with pytest.raises(ValueError, match=r"labels: expected a list of KittiObject"):
            kitti_frame_objects(scan, labels, calib)
    with pytest.raises(ValueError, match=r"calib: expected a KittiCalib"):
        kitti_frame_objects(scan, [car], {"R0_rect": np.eye(3)})
    scan[2, 1] = np.nan
    with pytest.raises(ValueError, match=r"velodyne: expected finite values"):
        kitti_frame_objects(scan, [car], calib)


# --- PCN layout, VoteNet ScanNet, Scan2CAD boxes ---


def test_pcn_layout(tmp_path):
    (tmp_path / "cars").mkdir()
    (tmp_path / "bboxes").mkdir()
    corners = Box3D(center=np.array([5.0, 1.0, -0.8]), size=np.array([4.0, 1.8, 1.6]), yaw=0.2).corners()
    for i, n in enumerate((3, 7)):
        points = np.full((n, 3), float(i), dtype=np.float32)
        write_pcd(tmp_path / "cars" / f"car_{i}.pcd", points, encoding="ascii")
        np.savetxt(tmp_path / "bboxes" / f"car_{i}.txt", corners)
    (tmp_path / "index.json").write_text(
        '{"cars": [{"id": "car_0", "n_points": 3}, {"id": "car_1", "n_points": 7}]}'
    )
    points, read_corners = read_pcn_car(tmp_path / "cars" / "car_1.pcd", tmp_path / "bboxes" / "car_1.txt")
    assert points.shape == (7, 3) and np.allclose(read_corners, corners)
    listed = [(car_id, len(p)) for car_id, p, _ in iter_pcn_cars(tmp_path)]
    assert listed == [("car_0", 3), ("car_1", 7)]
    assert [c["n_points"] for c in read_index(tmp_path)["cars"]] == [3, 7]
    (tmp_path / "bboxes" / "car_1.txt").write_text("1 2 3\n")
    with pytest.raises(ValueError, match=r"car_1\.txt: expected 8 lines of 3 corner coordinates"):
        list(iter_pcn_cars(tmp_path))
    (tmp_path / "index.json").write_text('{"cars": [{"id": "car_0"}]}')
    with pytest.raises(ValueError, match=r"index\.json: expected an object with a 'cars' list"):
        read_index(tmp_path)


def test_votenet_scene(tmp_path):
    rng = np.random.default_rng(3)
    folder = tmp_path / "scene0001_00"
    folder.mkdir()
    prefix = folder / "scene0001_00"
    vert = np.hstack([rng.normal(size=(30, 3)), rng.integers(0, 256, (30, 3))]).astype(np.float32)
    np.save(f"{prefix}_vert.npy", vert)
    np.save(f"{prefix}_bbox.npy", np.array([[0, 0, 0.5, 1, 1, 1, 5]], dtype=np.float64))
    np.save(f"{prefix}_ins_label.npy", np.arange(30, dtype=np.uint32))
    np.save(f"{prefix}_sem_label.npy", np.full(30, 5, dtype=np.uint32))
    for source in (prefix, folder):
        scene = read_votenet_scene(source)
        assert np.array_equal(scene.vert, vert) and scene.bbox.shape == (1, 7)
        assert scene.ins_label.dtype == np.int64 and scene.sem_label.tolist() == [5] * 30
    cloud = load_points(f"{prefix}_vert.npy")
    assert np.array_equal(cloud.points, vert[:, :3]) and np.array_equal(
        cloud.colors, vert[:, 3:].astype(np.uint8)
    )
    np.save(f"{prefix}_sem_label.npy", np.full(29, 5, dtype=np.uint32))
    with pytest.raises(ValueError, match=r"scene0001_00_sem_label\.npy: expected \(30,\) integer labels"):
        read_votenet_scene(prefix)
    np.save(f"{prefix}_vert.npy", np.array([{"a": 1}], dtype=object))
    with pytest.raises(ValueError, match=r"scene0001_00_vert\.npy: not a readable \.npy array"):
        read_votenet_scene(prefix)


def test_scan2cad_boxes(tmp_path):
    path = tmp_path / "gt.json"
    path.write_text(
        '{"boxes": [{"class": "chair", "box3d_center_size_heading": [1, 2, 0.5, 0.6, 0.5, 0.9, -1.3],'
        ' "cad_to_scan_4x4": [[1,0,0,1],[0,1,0,2],[0,0,1,0],[0,0,0,1]], "n_scan_points_inside": 12}]}'
    )
    (box,) = read_scan2cad_boxes(path)
    assert box.class_name == "chair" and box.center.tolist() == [1, 2, 0.5] and box.heading == -1.3
    assert (
        box.size.tolist() == [0.6, 0.5, 0.9]
        and box.cad_to_scan.shape == (4, 4)
        and box.n_scan_points_inside == 12
    )
    path.write_text(
        '{"boxes": [{"class": "chair", "box3d_center_size_heading": [1, 2, 0.5, 0.6, 0.5, 0.9]}]}'
    )
    with pytest.raises(ValueError, match=r"gt\.json: box 0: expected 7 finite values"):
        read_scan2cad_boxes(path)


# --- load_points dispatch ---


def test_load_points_dispatch(tmp_path, cloud):
    points, colors = cloud
    expected = {
        "a.ply": ply_bytes(points, colors),
        "a.pcd": pcd_bytes(points, colors, encoding="binary_compressed"),
        "a.bin": points.tobytes(),
    }
    for filename, data in expected.items():
        result = load_points(data, filename, columns=3)
        assert np.array_equal(result.points, points), filename
        (tmp_path / filename).write_bytes(data)
        assert np.array_equal(load_points(tmp_path / filename, columns=3).points, points)
    assert np.array_equal(load_points(expected["a.pcd"], "PCD").colors, colors)  # a bare format name
    buffer = io.BytesIO()
    np.save(buffer, points)
    assert np.array_equal(load_points(buffer.getvalue(), ".npy").points, points)
    text = "\n".join(" ".join(f"{v:.9g}" for v in row) for row in points).encode()
    assert np.array_equal(load_points(text, "scan.xyz").points, points)
    csv = b"# x,y,z,r,g,b\n1,2,3,0.0,0.5,1.0\n4,5,6,1,0,0\n"
    result = load_points(csv, "p.csv")
    assert result.points.tolist() == [[1, 2, 3], [4, 5, 6]] and result.colors.tolist() == [
        [0, 128, 255],
        [255, 0, 0],
    ]


@pytest.mark.parametrize("nonfinite", [None, "drop"])
@pytest.mark.parametrize("columns", [0, 1.5, -1, 2, "4", True, 10**30])
def test_load_points_checks_bin_columns(columns, nonfinite):
    with pytest.raises(ValueError, match=r"columns: expected an int in \[3, 1024\]"):  # was ZeroDivisionError, TypeError ...
        load_points(np.zeros((4, 4), np.float32).tobytes(), "a.bin", columns=columns, nonfinite=nonfinite)


def test_load_points_drops_nonfinite_bin_rows():
    values = np.arange(16, dtype=np.float32).reshape(4, 4)
    values[1, 2] = np.nan
    assert load_points(values.tobytes(), "a.bin", nonfinite="drop").points.tolist() == values[[0, 2, 3], :3].tolist()
    with pytest.raises(ValueError, match=r"a\.bin: 1 of 4 points have non-finite coordinates \(first at index 1\)"):
        load_points(values.tobytes(), "a.bin")


def test_an_empty_csv_field_is_refused_not_shifted():
    # "1,2,,4" was read as the point (1, 2, 4): the empty z vanished in the whitespace split and the 4th value
    # took its place
    for data, line in ((b"1,2,,4\n", 1), (b"1,2,3\n,4,5\n", 2), (b"1,2,3\n4, ,5,6\n", 2)):
        with pytest.raises(ValueError, match=rf"t\.csv: line {line}: an empty field between commas"):
            load_points(data, "t.csv")
    # a trailing comma shifts nothing, and commas in comments are not fields
    assert load_points(b"# x,,y\n1,2,3,\n4,5,6,\n", "t.csv").points.tolist() == [[1, 2, 3], [4, 5, 6]]


def test_load_points_errors():
    with pytest.raises(ValueError, match=r"filename_or_format: unsupported format 'a\.las'"):
        load_points(b"", "a.las")
    with pytest.raises(ValueError, match=r"filename_or_format: required"):
        load_points(b"")
    for fmt in (5, b"ply"):
        with pytest.raises(ValueError, match=r"filename_or_format: expected a file name or one of \('ply'"):
            load_points(b"", fmt)
    with pytest.raises(ValueError, match=r"t\.txt: line 2 has 2 values, the rows before it 3"):
        load_points(b"1 2 3\n4 5\n", "t.txt")
    with pytest.raises(ValueError, match=r"t\.txt: line 3: non-numeric value 'x'"):
        load_points(b"1 2 3\n# a comment\n4 x 6\n", "t.txt")
    with pytest.raises(ValueError, match=r"t\.xyz: expected an \(N, C >= 3\) table"):
        load_points(b"1 2\n4 5\n", "t.xyz")
    with pytest.raises(ValueError, match=r"u\.ply: malformed PLY"):
        load_points(
            b"ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nend_header\n", "u.ply"
        )


@given(st.text(alphabet=st.sampled_from(list("ab ,\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029")), max_size=40))
def test_count_lines_bounds_every_way_the_readers_split_lines(text):
    # what the size guards count before a file is parsed: never fewer lines than a reader will find
    data = text.encode()
    n = count_lines(data)
    assert n == len(text.splitlines())
    assert len(data.splitlines()) <= n


@given(st.text(alphabet=st.sampled_from(list("ab \n\r\x0b\x0c\x1c\x1d\x1e\x1f\x85\u2028\u2029")), max_size=40))
def test_split_lines_is_str_splitlines_one_line_at_a_time(text):
    from model_core.data.formats import split_lines

    assert list(split_lines(text)) == text.splitlines()


def test_a_source_that_is_no_file_is_named(tmp_path):
    with pytest.raises(IsADirectoryError, match=r"a directory; expected a point-cloud file"):  # was "no such file"
        load_points(tmp_path, "ply")
    with pytest.raises(FileNotFoundError, match=r"no such file"):
        load_points(tmp_path / "missing.ply")
    with pytest.raises(ValueError, match=r"source: expected a path, bytes or a binary stream, got int"):  # TypeError
        load_points(123, "ply")


def test_a_table_splits_rows_where_the_service_counts_lines():
    """numpy's text reader takes a form feed or vertical tab for a space within a row, where str.splitlines() and
    the service's line count (count_lines) end the line there: "1 2 3\\f4 5 6" was one point of nine values."""
    for sep in ("\x0b", "\x0c", "\x1c", "\x1d", "\x1e"):
        data = f"1 2 3{sep}4 5 6{sep}7 8 9\n".encode()
        cloud = load_points(data, "t.xyz")
        assert cloud.points.tolist() == [[1, 2, 3], [4, 5, 6], [7, 8, 9]] and not cloud.extra, repr(sep)
        assert count_lines(data) == 3


def test_a_table_read_the_slow_way_keeps_its_values_in_one_buffer():
    """A table numpy refuses is read line by line to name the bad line: its values used to be kept as one Python
    string each (371 MB for 27 MiB of text), now as float64 (8 bytes a value, the text at least 2)."""
    import tracemalloc

    rows = np.random.default_rng(0).normal(size=(20_000, 3))
    good = "\n".join(" ".join(f"{v:.6f}" for v in r) for r in rows).encode() + b"\n"
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=r"line 20001: non-numeric value 'x'"):
            load_points(good + b"1 2 x\n", "t.xyz")  # numpy refuses: the slow path reads every line first
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert peak < 4 * len(good), f"{peak / len(good):.1f} x the text"  # 3.0 now, 16.7 before
    # and what it reads is what numpy reads (here sent the slow way by a vertical tab, a line break to both)
    np.testing.assert_array_equal(load_points(good.replace(b"\n", b"\x0b", 1), "t.xyz").points,
                                  load_points(good, "t.xyz").points)


@given(st.lists(st.tuples(st.integers(0, 25), st.sampled_from([b"\n", b"\r", b"\r\n", b""])), max_size=8),
       st.integers(0, 3))
def test_check_line_lengths_finds_the_first_long_line_across_its_pieces(lines, start):
    """Against a plain split, with a 10-byte limit and 7-byte pieces, so that lines cross the pieces' edges."""
    import re
    from unittest import mock

    from model_core.data import cloud

    data = b"".join(b"a" * n + end for n, end in lines)
    expected, pos = None, start
    for line in re.split(rb"[\r\n]", data[start:]):
        if len(line) > 10:
            expected = pos
            break
        pos += len(line) + 1
    with mock.patch.object(cloud, "MAX_LINE_BYTES", 10), mock.patch.object(cloud, "_LINE_PIECE", 7):
        if expected is None:
            cloud.check_line_lengths(data, "t", start)
        else:
            with pytest.raises(ValueError, match=rf"^t: a line longer than 10 bytes \(from byte {expected}\)"):
                cloud.check_line_lengths(data, "t", start)


def test_sixteen_bit_ply_colours_are_scaled_not_clipped():
    # a ushort colour of 65535 32768 0 came back as 255 255 0
    from model_core.data.ply import read_ply

    header = (b"ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\nproperty float z\n"
              b"property ushort red\nproperty ushort green\nproperty ushort blue\nend_header\n")
    cloud = read_ply(header + b"0 0 0 65535 32768 0\n1 1 1 257 0 514\n")
    assert cloud.colors.tolist() == [[255, 128, 0], [1, 0, 2]]
    small = read_ply(header + b"0 0 0 255 128 0\n1 1 1 1 0 2\n")  # 8-bit values in a ushort: as they are
    assert small.colors.tolist() == [[255, 128, 0], [1, 0, 2]]


def test_bin_columns_take_numpy_integers():
    data = np.arange(12, dtype="<f4").tobytes()
    np.testing.assert_array_equal(load_points(data, "a.bin", columns=np.int64(3)).points,
                                  load_points(data, "a.bin", columns=3).points)


@pytest.mark.parametrize("sep", [b"\t", b"  ", b" \t "])
def test_ascii_pcd_values_may_be_split_by_any_run_of_spaces_and_tabs(sep):
    # as PCL reads them; pypcd4 (numpy, delimiter " ") refused a tab-separated file
    from model_core.data.pcd import pcd_bytes, read_pcd

    pts = np.random.default_rng(3).normal(size=(20, 3)).astype(np.float32)
    data = pcd_bytes(pts, encoding="ascii")
    start = data.index(b"DATA ascii\n") + len(b"DATA ascii\n")
    rows = data[start:].replace(b" ", sep).replace(b"\n", b" \n" + sep.strip(b" ") + b" ")
    np.testing.assert_array_equal(read_pcd(data[:start] + rows).points, pts)


@pytest.mark.parametrize("fmt", ["bin", "npy", "xyz", "ply", "pcd"])
def test_every_format_refuses_nonfinite_coordinates_and_carries_a_nan_attribute(fmt):
    """One rule for every reader: a point whose x, y or z is NaN is a NonFiniteError (the service's 422), while a
    NaN in another column (an intensity the sensor did not measure) is carried through as the file has it. The
    KITTI .bin reader used to refuse the NaN intensity that the other formats read."""
    from model_core.data.cloud import NonFiniteError
    from model_core.data.pcd import pcd_bytes
    from model_core.data.ply import ply_bytes

    points = np.arange(12, dtype=np.float32).reshape(4, 3)
    intensity = np.array([0.5, np.nan, 0.25, 1.0], np.float32)

    def encoded(xyz: np.ndarray) -> bytes:
        if fmt == "bin":
            return np.column_stack([xyz, intensity]).astype("<f4").tobytes()
        if fmt == "npy":
            buf = io.BytesIO()
            np.save(buf, np.column_stack([xyz, intensity]).astype(np.float32))
            return buf.getvalue()
        if fmt == "xyz":
            return "\n".join(" ".join(repr(float(v)) for v in row) for row in np.column_stack([xyz, intensity])).encode()
        if fmt == "ply":
            return ply_bytes(xyz, extra={"intensity": intensity})
        return pcd_bytes(xyz, extra={"intensity": intensity})

    cloud = load_points(encoded(points), f"scan.{fmt}")
    assert np.array_equal(cloud.points, points)
    (key,) = [k for k in cloud.extra if k != "ring"]
    assert np.array_equal(cloud.extra[key], intensity, equal_nan=True)
    broken = points.copy()
    broken[2, 1] = np.nan
    with pytest.raises(NonFiniteError, match=rf"scan\.{fmt}: 1 of 4 points have non-finite coordinates"):
        load_points(encoded(broken), f"scan.{fmt}", nonfinite="raise")  # PCD drops such points by default


def test_a_nan_colour_is_a_nonfinite_error_unless_its_point_is_dropped():
    """A colour has to become 0-255, so a NaN one is refused as a NaN coordinate is (NonFiniteError, the service's
    422, not a damaged file's 400); on a point that is itself dropped (nonfinite='drop') it is dropped with it."""
    from model_core.data.cloud import NonFiniteError
    from model_core.data.ply import ply_bytes

    table = b"0 0 0 0.5 0.5 0.5\n1 1 1 0.5 nan 0.5\n"
    with pytest.raises(NonFiniteError, match=r"c\.xyz: 1 colours are NaN or Inf \(first at index 1\)"):
        load_points(table, "c.xyz")
    ply = ply_bytes(np.zeros((2, 3), np.float32), extra={"red": np.array([0.5, np.nan], np.float32),
                                                          "green": np.zeros(2, np.float32),
                                                          "blue": np.zeros(2, np.float32)})
    with pytest.raises(NonFiniteError, match=r"c\.ply: 1 colours are NaN or Inf"):
        load_points(ply, "c.ply")
    dropped = load_points(b"0 0 0 0.5 0.5 0.5\nnan 1 1 nan nan nan\n", "d.xyz", nonfinite="drop")
    assert dropped.points.tolist() == [[0, 0, 0]] and dropped.colors.tolist() == [[128, 128, 128]]
