"""Damaged and hostile files: every reader answers a ValueError naming the file, or a cloud, and nothing else;
and a header's claims (a shape, an element count, a COUNT, a decompressed size) are checked against the bytes that
are there before anything is allocated for them.

The cases each come from fuzzing the readers (mutated copies of valid files, `python -m bench.fuzz`; docs/data.md):
before the fixes they raised MemoryError (a .npy shape of 10**12 rows, a PLY 'element face 10**11'), OverflowError (a
.npy shape beyond a C long, an ASCII PLY colour of 935 for a uchar), tokenize.TokenError (a damaged .npy header)
or spent a minute and GBs building a PCD dtype with COUNT 10**11. The property tests at the end run the same kind
of mutation on every format (the command runs it for as long as one likes).
"""

from __future__ import annotations

import contextlib
import io
import re
import struct
import time
import tracemalloc

import numpy as np
import plyfile
import pytest
from hypothesis import HealthCheck, given, settings

from bench.fuzz import valid_files
from model_core.data.npy import declared_shape, npy_bytes, read_npy
from model_core.data.pcd import declared_data_bytes, pcd_bytes, read_pcd
from model_core.data.ply import declared_vertices, ply_bytes, read_ply, read_ply_mesh
from tests.mutations import mutated

POINTS = np.random.default_rng(0).normal(size=(40, 3)).astype(np.float32)
COLORS = np.random.default_rng(1).integers(0, 256, size=(40, 3)).astype(np.uint8)


NPY = npy_bytes(POINTS)


def _refused(read, data: bytes, match: str) -> None:
    """read(data) raises ValueError matching `match`, within a second and without allocating 100 MB on the way.

    The peak is tracemalloc's (Python objects and numpy arrays alike), counted from this call: the process's own
    peak RSS (ru_maxrss) would not move for a reader that allocates less than what an earlier test already took."""
    start = time.perf_counter()
    tracemalloc.start()
    try:
        with pytest.raises(ValueError, match=match):
            read(data)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    assert time.perf_counter() - start < 1.0
    assert peak < 100 * 2**20, f"{peak / 2**20:.0f} MB allocated on the way to the error"


# --- .npy ---


@pytest.mark.parametrize("version", [(1, 0), (2, 0), (3, 0)])
@pytest.mark.parametrize("order", ["C", "F"])
def test_npy_reads_every_format_version_and_order(version, order):
    a = np.asarray(np.arange(30, dtype=np.float64).reshape(10, 3), order=order)
    out = read_npy(npy_bytes(a, version), "a.npy")
    assert np.array_equal(out, a) and out.dtype == a.dtype
    assert declared_shape(npy_bytes(a, version)) == (10, 3)
    assert np.array_equal(read_npy(npy_bytes(a, version) + b"trailing"), a)  # as np.load: bytes after the array ignored


@pytest.mark.parametrize("damage, match", [
    (lambda b: b.replace(b"(40, 3)", b"(1000000000000, 3)"),
     r"a\.npy: the \.npy header declares shape \(1000000000000, 3\)"),
    (lambda b: b.replace(b"(40, 3)", b"(99999999999999999999999999999999, 3)"),
     r"a\.npy: not a readable \.npy array \(ValueError: shape .* is larger than numpy can index"),
    (lambda b: b.replace(b"(40, 3)", b"(0, 99999999999999999999999999999999)"),
     r"a\.npy: not a readable \.npy array \(ValueError: shape .* is larger than numpy can index"),
    (lambda b: b.replace(b"(40, 3)", b"(True, 3)"), r"a\.npy: not a readable \.npy array \(ValueError: shape \(True, "
                                                    r"3\): expected whole-number dimensions"),
    (lambda b: b.replace(b"(40, 3), }", b"(40, 3), \x8e"), r"a\.npy: not a readable \.npy array \(TokenError"),
    (lambda b: b.replace(b"(40, 3)", b"(-40, 3)"), r"a\.npy: not a readable \.npy array \(ValueError: negative dimension"),
    (lambda b: b.replace(b"'shape'", b"'shzpe'"), r"a\.npy: not a readable \.npy array"),
    (lambda b: b.replace(b"False", b"Falsen"), r"a\.npy: not a readable \.npy array"),
    (lambda b: b[:-5], r"a\.npy: the \.npy header declares shape \(40, 3\) of float32 \(480 bytes of data\), the "
                       r"file holds 475"),
    (lambda b: b[:6], r"a\.npy: not a readable \.npy array"),
    (lambda b: b"", r"a\.npy: not a readable \.npy array"),
])
def test_npy_damaged_headers_are_value_errors(damage, match):
    _refused(lambda d: read_npy(d, "a.npy"), damage(NPY), match)


def test_npy_sub_array_dtype_is_a_value_error():
    """A descr such as ('<f4', (3,)) puts an axis inside the dtype, which np.load itself fails to read back; before,
    the reshape to the header's (N,) raised numpy's unlabelled error."""
    header = b"{'descr': ('<f4', (3,)), 'fortran_order': False, 'shape': (40,), }"
    header += b" " * (-(len(header) + 11) % 64) + b"\n"
    data = b"\x93NUMPY\x01\x00" + len(header).to_bytes(2, "little") + header + POINTS.tobytes()
    _refused(lambda d: read_npy(d, "s.npy"), data, r"s\.npy: not a readable \.npy array \(ValueError: a sub-array dtype")
    assert declared_shape(data) is None


def test_npy_object_arrays_are_refused_without_unpickling():
    buf = io.BytesIO()
    np.save(buf, np.array([[1, "a", None]], dtype=object), allow_pickle=True)
    with pytest.raises(ValueError, match=r"o\.npy: a \.npy array of Python objects"):
        read_npy(buf.getvalue(), "o.npy")


def test_npy_declared_shape_from_the_header_alone():
    assert declared_shape(NPY.replace(b"(40, 3)", b"(1000000000000, 3)")) == (10**12, 3)
    assert declared_shape(b"not an npy") is None and declared_shape(NPY.replace(b"False", b"Falsen")) is None


# --- PLY ---


def test_ply_colour_out_of_its_type_range_is_a_value_error():
    text = ply_bytes(POINTS[:3], COLORS[:3], binary=False)
    first = text.split(b"end_header\n")[1].split(b"\n")[0]
    for value in (b"935", b"-3", b"99999999999999999999999"):
        bad = text.replace(first, first.rsplit(b" ", 3)[0] + b" " + value + b" 7 7", 1)
        _refused(lambda d: read_ply(d, name="c.ply"), bad, r"c\.ply: malformed PLY")


@pytest.mark.parametrize("binary", [True, False])
def test_ply_element_counts_the_file_cannot_hold_are_refused_before_allocation(binary):
    # plyfile allocates the declared rows first: 10**12 vertices of 15 bytes would be 15 TB
    data = ply_bytes(POINTS, COLORS, binary=binary)
    _refused(lambda d: read_ply(d, name="c.ply"), data.replace(b"element vertex 40", b"element vertex 1000000000000"),
             r"c\.ply: malformed PLY: the header declares 1000000000000 vertex rows, at least \d+ bytes, .* \(truncated\?\)")
    mesh = (b"ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n"
            b"element face 1\nproperty list uchar int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n3 0 1 2\n")
    assert read_ply_mesh(mesh)[1].tolist() == [[0, 1, 2]]
    _refused(lambda d: read_ply_mesh(d, name="m.ply"), mesh.replace(b"face 1", b"face 300000000000"),
             r"m\.ply: malformed PLY: the header declares 3 vertex, 300000000000 face rows")


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("count", [b"-0", b"+40", b"4_0", b"0x28", b"+10000000000"])
def test_ply_count_in_other_than_decimal_digits_is_a_value_error(binary, count):
    # plyfile reads any count int() reads: "-0" gave 0 points of 40 without a word, "+10000000000" slipped past the
    # size check and asked for 112 GiB, and "4_0" was read as 4 by the old pattern and as 40 by plyfile
    data = ply_bytes(POINTS, binary=binary).replace(b"element vertex 40", b"element vertex " + count)
    _refused(lambda d: read_ply(d, name="c.ply"), data,
             rf"c\.ply: malformed PLY: element 'vertex': expected a count in decimal digits, got '{re.escape(count.decode())}'")
    assert declared_vertices(data) is None


@pytest.mark.parametrize("binary", [True, False])
def test_ply_element_lines_are_read_as_plyfile_reads_them(binary):
    # plyfile strips each header line: an indented element line is still an element line, for the size check too
    data = ply_bytes(POINTS, binary=binary).replace(b"element vertex 40", b"  element vertex 40")
    assert np.array_equal(read_ply(data, name="c.ply").points, POINTS) and declared_vertices(data) == 40
    huge = data.replace(b"  element vertex 40", b"  element vertex 10000000000")
    assert declared_vertices(huge) == 10**10
    _refused(lambda d: read_ply(d, name="c.ply"), huge, r"c\.ply: malformed PLY: the header declares 10000000000 vertex rows")


@pytest.mark.parametrize("binary", [True, False])
@pytest.mark.parametrize("layout", ["cr", "crlf", "long header"])
def test_ply_size_check_sees_every_header_plyfile_reads(binary, layout):
    # plyfile reads headers whose lines end in \r alone, and headers of any length; the size check used to look
    # for "end_header\n" in the first 64 KiB only, so such a header skipped it and a 100-byte file with
    # "element vertex 1000000000000" made plyfile ask for 11 TiB (and declared_vertices said nothing)
    data = ply_bytes(POINTS, binary=binary)
    end = data.index(b"end_header\n") + len(b"end_header\n")
    header, body = data[:end], data[end:]
    if layout == "long header":
        header = header.replace(b"\nelement", b"\ncomment " + b"x" * 70_000 + b"\nelement", 1)
    else:
        header = header.replace(b"\n", b"\r" if layout == "cr" else b"\r\n")
        if not binary:
            body = body.replace(b"\n", b"\r" if layout == "cr" else b"\r\n")
    good = header + body
    assert declared_vertices(good) == 40
    np.testing.assert_array_equal(read_ply(good, name="c.ply").points, POINTS)
    huge = good.replace(b"element vertex 40", b"element vertex 1000000000000")
    assert declared_vertices(huge) == 10**12
    _refused(lambda d: read_ply(d, name="c.ply"), huge, r"c\.ply: malformed PLY: the header declares 1000000000000 vertex rows")


def test_ply_without_an_end_header_line_is_refused():
    data = ply_bytes(POINTS, binary=False)
    _refused(lambda d: read_ply(d, name="c.ply"), data.replace(b"end_header", b"end_headr"),
             r"c\.ply: malformed PLY: no end_header line")
    assert declared_vertices(data.replace(b"end_header", b"end_headr")) is None


@pytest.mark.parametrize("text", [True, False])
def test_ply_list_typed_xyz_is_a_value_error_naming_the_file(text):
    vertex = np.empty(2, dtype=[("x", "O"), ("y", "<f4"), ("z", "<f4")])
    vertex["x"], vertex["y"], vertex["z"] = [np.zeros(2, np.float32), np.ones(1, np.float32)], 0, 0
    buf = io.BytesIO()
    plyfile.PlyData([plyfile.PlyElement.describe(vertex, "vertex", val_types={"x": "f4"})], text=text).write(buf)
    _refused(lambda d: read_ply(d, name="l.ply"), buf.getvalue(), r"l\.ply: list property 'x' on vertices is not "
             r"supported")  # was numpy's "setting an array element with a sequence."


# --- PCD ---


def test_pcd_counts_are_bounded_before_pypcd4_builds_its_dtype():
    data = pcd_bytes(POINTS, encoding="ascii")
    _refused(lambda d: read_pcd(d, name="c.pcd"), data.replace(b"COUNT 1 1 1", b"COUNT 1 199999999999 1"),
             r"c\.pcd: PCD header COUNT gives 200000000001 values per point, at most 1024 are read")
    for line, match in ((b"SIZE 4 4 4", b"SIZE 4 x 4"), (b"SIZE 4 4 4", b"SIZE 4 3 4"), (b"WIDTH 40", b"WIDTH")):
        _refused(lambda d: read_pcd(d, name="c.pcd"), data.replace(line, match), r"c\.pcd: PCD header")


def test_pcd_binary_sizes_are_checked_against_the_file():
    binary = pcd_bytes(POINTS, encoding="binary")
    _refused(lambda d: read_pcd(d, name="c.pcd"), binary.replace(b"POINTS 40", b"POINTS 40000000000000")
             .replace(b"WIDTH 40", b"WIDTH 40000000000000"), r"c\.pcd: PCD header says POINTS 40000000000000")
    packed = pcd_bytes(POINTS, encoding="binary_compressed")
    offset = packed.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n")
    compressed, uncompressed = struct.unpack_from("<II", packed, offset)
    assert uncompressed == 40 * 12
    bomb = packed[:offset] + struct.pack("<II", compressed, 2**32 - 1) + packed[offset + 8:]
    _refused(lambda d: read_pcd(d, name="c.pcd"), bomb, r"c\.pcd: PCD binary_compressed data says it decompresses "
             r"to 4294967295 bytes, the header's points x fields make 480")
    short = packed[:offset] + struct.pack("<II", 10**6, uncompressed) + packed[offset + 8:]
    _refused(lambda d: read_pcd(d, name="c.pcd"), short, r"c\.pcd: PCD binary_compressed data says 1000000 compressed")
    assert declared_data_bytes(packed) == 480 and declared_data_bytes(b"junk") is None


@pytest.mark.parametrize("encoding", ["ascii", "binary"])
def test_pcd_xyz_with_count_above_one_is_a_value_error_naming_the_file(encoding):
    table = POINTS.reshape(30, 4)  # x twice, y, z: 16-byte rows
    body = "".join(f"{a} {b} {c} {d}\n" for a, b, c, d in table).encode() if encoding == "ascii" else table.tobytes()
    data = (b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 2 1 1\nWIDTH 30\nHEIGHT 1\n"
            b"VIEWPOINT 0 0 0 1 0 0 0\nPOINTS 30\nDATA " + encoding.encode() + b"\n" + body)
    _refused(lambda d: read_pcd(d, name="c.pcd"), data,
             r"c\.pcd: PCD fields x y z must have COUNT 1, got \{'x': 2, 'y': 1, 'z': 1\}")  # was "no field of name x"


# --- every format: mutated valid files ---


def _check_well_formed(result: object) -> None:
    """What a reader promises when it answers: (N, 3) finite float32 points, colours None or (N, 3) uint8, every
    extra attribute N long; a mesh's faces (F, 3) int64 indices of its vertices. Labels and calibrations pass."""
    from model_core.data.cloud import PointCloud

    if isinstance(result, PointCloud):  # a NamedTuple: before the (cloud, faces) pair
        cloud, faces = result, None
    elif isinstance(result, tuple) and len(result) == 2 and isinstance(result[0], PointCloud):
        cloud, faces = result
    else:
        return
    n = len(cloud.points)
    assert cloud.points.dtype == np.float32 and cloud.points.shape == (n, 3) and np.isfinite(cloud.points).all()
    assert cloud.colors is None or (cloud.colors.dtype == np.uint8 and cloud.colors.shape == (n, 3))
    assert all(len(v) == n for v in cloud.extra.values()), {k: v.shape for k, v in cloud.extra.items()}
    if faces is not None:
        assert faces.dtype == np.int64 and faces.ndim == 2 and faces.shape[1] == 3
        assert faces.size == 0 or (faces.min() >= 0 and faces.max() < n)


@pytest.mark.parametrize("fmt", list(valid_files()))
def test_mutated_files_give_a_cloud_or_a_value_error(fmt):
    from bench.fuzz import _cloud

    data, read = valid_files()[fmt]
    valid = read(data)  # the unmutated file is valid, and reads as the cloud it was written from
    _check_well_formed(valid)
    if fmt not in ("ply mesh", "kitti label", "kitti calib"):
        np.testing.assert_allclose(valid.points, _cloud()[0], rtol=1e-5, atol=1e-6)

    @settings(max_examples=250, deadline=None, suppress_health_check=list(HealthCheck))
    @given(mutated(data))
    def check(damaged: bytes) -> None:
        start = time.perf_counter()
        result = None
        with contextlib.suppress(ValueError):
            result = read(damaged)
        assert time.perf_counter() - start < 2.0, "a damaged file took seconds to refuse"
        _check_well_formed(result)  # a cloud, when not a ValueError: never NaN points or misaligned colours

    check()


def _pcd_with(encoding: str, old: bytes, new: bytes) -> bytes:
    data = pcd_bytes(POINTS, encoding=encoding)
    assert old in data
    return data.replace(old, new, 1)


@pytest.mark.parametrize(("data", "match"), [
    # pypcd4's own messages were "('F', 2)", "unpack requires a buffer of 8 bytes" and pydantic's text
    (lambda: _pcd_with("binary", b"SIZE 4 4 4", b"SIZE 2 4 4"), r"c\.pcd: PCD field 'x' has TYPE F with SIZE 2"),
    (lambda: _pcd_with("binary", b"TYPE F F F", b"TYPE Q F F"), r"c\.pcd: PCD field 'x' has TYPE Q with SIZE 4"),
    (lambda: _pcd_with("binary", b"COUNT 1 1 1", b"COUNT 0 1 1"), r"c\.pcd: PCD header COUNT '0 1 1': expected counts"),
    (lambda: _pcd_with("binary", b"DATA binary", b"DATA"), r"c\.pcd: PCD header DATA line names no encoding"),
])
def test_pcd_header_damage_gets_a_message_naming_it(data, match):
    _refused(lambda d: read_pcd(d, name="c.pcd"), data(), match)


def test_pcd_corrupt_compressed_block_is_named_as_such():
    data = bytearray(pcd_bytes(POINTS, encoding="binary_compressed"))
    start = data.index(b"DATA binary_compressed\n") + len(b"DATA binary_compressed\n") + 8
    data[start : start + 32] = b"\xff" * 32  # was: "object of type 'NoneType' has no len()" or LZF's "error in ..."
    _refused(lambda d: read_pcd(d, name="c.pcd"), bytes(data), r"c\.pcd: PCD binary_compressed data is corrupt")


XYZ_PROPS = b"property float x\nproperty float y\nproperty float z\n"


@pytest.mark.parametrize("blank", [b"\x0b", b"\x0c", b"\x1c", b"\x1f"])
def test_ply_header_words_split_by_other_blanks_are_refused(blank):
    # plyfile splits header words on these too (str.split): 'element\vvertex\v10**13' was an element line to it and
    # none to the size check, and plyfile asked for 109 TiB while reading the header
    data = b"ply\nformat ascii 1.0\nelement" + blank + b"vertex" + blank + b"10000000000000\n" + XYZ_PROPS + b"end_header\n"
    _refused(lambda d: read_ply(d, name="c.ply"), data, rf"c\.ply: malformed PLY: the header holds the control "
             rf"character {re.escape(repr(blank))} at byte 28; expected words separated by spaces or tabs")
    assert declared_vertices(data) is None


def test_ply_elements_without_properties_count_a_byte_a_row():
    # plyfile's general path (a quad face is not mappable) visits every row of an element without properties:
    # a 260-byte file declaring 10**12 of them ran for hours
    quad = (b"ply\nformat binary_little_endian 1.0\nelement vertex 4\n" + XYZ_PROPS
            + b"element face 1\nproperty list uchar int vertex_indices\nelement pad {n}\nend_header\n")
    body = np.zeros(12, "<f4").tobytes() + struct.pack("<B4i", 4, 0, 1, 2, 3)
    assert read_ply_mesh(quad.replace(b"{n}", b"3") + body + b"\0\0\0")[1].tolist() == [[0, 1, 2], [0, 2, 3]]
    _refused(lambda d: read_ply(d, name="c.ply"), quad.replace(b"{n}", b"1000000000000") + body,
             r"c\.ply: malformed PLY: the header declares 4 vertex, 1 face, 1000000000000 pad rows")


def test_ply_face_indices_that_are_no_list_are_a_value_error():
    mesh = (b"ply\nformat ascii 1.0\nelement vertex 3\n" + XYZ_PROPS
            + b"element face 1\nproperty int vertex_indices\nend_header\n0 0 0\n1 0 0\n0 1 0\n2\n")
    with pytest.raises(ValueError, match=r"m\.ply: PLY face property 'vertex_indices' is a int32; expected a list"):
        read_ply_mesh(mesh, name="m.ply")  # was TypeError: object of type 'numpy.int32' has no len()


@pytest.mark.parametrize("kind", ["ply", "pcd", "xyz"])
def test_text_lines_over_the_limit_are_refused_before_they_are_split(kind):
    # one 3 MiB row after a header declaring one point: the readers split it into a Python object a value first
    # (a 59 MiB row took 2.4 GB to refuse); a row is one point or one element
    from model_core.data.cloud import MAX_LINE_BYTES
    from model_core.data.formats import load_points

    row = b" 0.1" * (3 * 2**20 // 4)
    if kind == "ply":
        data = b"ply\nformat ascii 1.0\nelement vertex 1\n" + XYZ_PROPS + b"end_header\n" + row + b"\n"
    elif kind == "pcd":
        data = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nWIDTH 1\nPOINTS 1\nDATA ascii\n" + row + b"\n"
    else:
        data = b"1 2 3\n" + row + b"\n"
    _refused(lambda d: load_points(d, f"c.{kind}"), data,
             rf"c\.{kind}: (malformed PLY: )?a line longer than {MAX_LINE_BYTES} bytes \(from byte {data.index(row)}\); "
             r"expected text lines of at most that")
    # a line at the limit is read (and refused, or not, for what it holds)
    assert load_points(b"1 2 3\n" + b" " * (MAX_LINE_BYTES - 6) + b"4 5 6\n", "c.xyz").points.tolist() == [
        [1, 2, 3], [4, 5, 6]]


@pytest.mark.parametrize("line", [b"Data binary\nPOINTS 10000000000000", "POINT\u017f 1".encode()])
def test_pcd_header_is_read_as_pypcd4_reads_it(line):
    # the header used to end at a DATA line in any case, where pypcd4 reads on to one in capitals, and to take
    # 'POINTſ' for POINTS (str.upper), where pypcd4 ignores it: either way pypcd4 read a POINTS of 10**13 that the
    # size check never saw, and asked for 120 TB
    header = b"VERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\nWIDTH 1\nHEIGHT 1\nPOINTS 1\n"
    data = header.replace(b"POINTS 1\n", line + b"\n") + b"DATA binary\n" + bytes(12)
    # the POINTS checked is now the one pypcd4 reads
    message = r"says POINTS 10000000000000" if line.startswith(b"Data") else r"'POINTſ 1': expected an ASCII keyword"
    _refused(lambda d: read_pcd(d, name="c.pcd"), data, rf"c\.pcd: PCD header .*{message}")
    # and the service's size guard sees what pypcd4 would read (it used to see one 12-byte point)
    assert declared_data_bytes(data) == (12 * 10**13 if line.startswith(b"Data") else None)
    assert read_pcd(header + b"DATA binary\n" + bytes(12)).points.tolist() == [[0, 0, 0]]
