"""PointCloud2 codec: hand-built edge cases and real organised Kinect frames."""

from pathlib import Path
import re
import struct

from builtin_interfaces.msg import Time
import numpy as np
import pytest
from rclpy.time import Time as RclpyTime
from sensor_msgs.msg import PointCloud2, PointField

from cross_pcr_ros.core.errors import CrossPCRError, InputError
from cross_pcr_ros.ros.pointcloud2 import (pack_rgb, PointCloud2Error, pointcloud2_to_xyz,
                                           pointcloud2_to_xyz_rgb, read_fields, unpack_rgb,
                                           xyz_to_pointcloud2)

KINECT = Path(__file__).resolve().parents[1] / '..' / 'shared' / 'data' / 'kinect' / 'pcl'
KINECT_FILES = sorted(KINECT.glob('*.pcd')) if KINECT.is_dir() else []

_CODES = {'i1': PointField.INT8, 'u1': PointField.UINT8, 'i2': PointField.INT16,
          'u2': PointField.UINT16, 'i4': PointField.INT32, 'u4': PointField.UINT32,
          'f4': PointField.FLOAT32, 'f8': PointField.FLOAT64}


def make_cloud(points: np.ndarray, *, height: int = 1, row_pad: int = 0,
               bigendian: bool = False, is_dense: bool = True, pad_byte: int = 0xAB
               ) -> PointCloud2:
    """Build a PointCloud2 by hand from a structured array (its dtype's offsets and itemsize
    become the fields and point_step); rows are padded with ``row_pad`` garbage bytes."""
    points = np.asarray(points)
    order = '>' if bigendian else '<'
    fields = []
    for name in points.dtype.names:
        sub, offset = points.dtype.fields[name][:2]
        base, count = (sub.base, sub.shape[0]) if sub.shape else (sub, 1)
        fields.append(PointField(name=name, offset=offset, datatype=_CODES[base.str[1:]],
                                 count=count))
    swapped = points.astype(points.dtype.newbyteorder(order))
    width = len(points) // height if height else 0
    rows = swapped.tobytes()
    step = points.dtype.itemsize
    data = b''.join(rows[r * width * step:(r + 1) * width * step] + bytes([pad_byte]) * row_pad
                    for r in range(height))
    msg = PointCloud2()
    msg.header.frame_id = 'camera'
    msg.height, msg.width = height, width
    msg.fields = fields
    msg.is_bigendian = bigendian
    msg.point_step = step
    msg.row_step = width * step + row_pad
    msg.is_dense = is_dense
    msg.data = data
    return msg


def structured(xyz: np.ndarray, *, dtype: dict) -> np.ndarray:
    arr = np.zeros(len(xyz), dtype=np.dtype(dtype))
    arr['x'], arr['y'], arr['z'] = xyz[:, 0], xyz[:, 1], xyz[:, 2]
    return arr


@pytest.fixture
def xyz() -> np.ndarray:
    return np.random.default_rng(0).normal(size=(50, 3)).astype(np.float32)


# -- encoder --------------------------------------------------------------------------------------
def test_round_trip_xyz_and_header(xyz):
    msg = xyz_to_pointcloud2(xyz, frame_id='camera', stamp=Time(sec=12, nanosec=34))
    assert (msg.height, msg.width, msg.point_step, msg.row_step) == (1, 50, 12, 600)
    assert [(f.name, f.offset, f.datatype, f.count) for f in msg.fields] == [
        ('x', 0, PointField.FLOAT32, 1), ('y', 4, PointField.FLOAT32, 1),
        ('z', 8, PointField.FLOAT32, 1)]
    assert msg.header.frame_id == 'camera' and msg.header.stamp.sec == 12
    assert msg.is_dense and not msg.is_bigendian and len(msg.data) == 600
    out = pointcloud2_to_xyz(msg)
    assert out.dtype == np.float32 and out.flags.c_contiguous
    np.testing.assert_array_equal(out, xyz)


def test_stamp_accepts_rclpy_time(xyz):
    msg = xyz_to_pointcloud2(xyz, frame_id='map', stamp=RclpyTime(seconds=3, nanoseconds=5))
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (3, 5)


def test_rgb_round_trip_is_0x00rrggbb_and_never_nan(xyz):
    rgb = np.random.default_rng(1).integers(0, 256, size=(50, 3), dtype=np.uint8)
    rgb[0] = 255
    msg = xyz_to_pointcloud2(xyz, frame_id='camera', rgb=rgb)
    assert [f.name for f in msg.fields] == ['x', 'y', 'z', 'rgb']
    assert msg.fields[3].offset == 12 and msg.fields[3].datatype == PointField.FLOAT32
    assert msg.point_step == 16
    packed = read_fields(msg, ['rgb'])['rgb']
    assert packed.dtype == np.float32 and not np.isnan(packed).any()
    bits = packed.view(np.uint32)
    assert (bits >> 24 == 0).all()
    assert bits[0] == 0x00FFFFFF
    np.testing.assert_array_equal(unpack_rgb(packed), rgb)
    points, colours = pointcloud2_to_xyz_rgb(msg)
    np.testing.assert_array_equal(points, xyz)
    np.testing.assert_array_equal(colours, rgb)


def test_unpack_rgba_alpha_and_uint32():
    packed = np.array([0x80102030, 0xFF0000FF], dtype=np.uint32)
    np.testing.assert_array_equal(unpack_rgb(packed, alpha=True),
                                  [[0x10, 0x20, 0x30, 0x80], [0, 0, 0xFF, 0xFF]])
    np.testing.assert_array_equal(unpack_rgb(packed.view(np.float32)), [[16, 32, 48], [0, 0, 255]])
    with pytest.raises(PointCloud2Error):
        unpack_rgb(np.zeros(3, dtype=np.float64))


def test_pack_rgb_checks_input():
    with pytest.raises(PointCloud2Error):
        pack_rgb(np.zeros((4, 2), dtype=np.uint8))
    with pytest.raises(PointCloud2Error):
        pack_rgb(np.full((4, 3), 300))
    assert pack_rgb(np.full((2, 3), 7, dtype=np.int64)).view(np.uint32)[0] == 0x070707


def test_encode_organised_with_nan_marks_not_dense():
    grid = np.random.default_rng(2).normal(size=(3, 4, 3)).astype(np.float32)
    grid[1, 2] = np.nan
    msg = xyz_to_pointcloud2(grid, frame_id='camera')
    assert (msg.height, msg.width, msg.row_step) == (3, 4, 48) and not msg.is_dense
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg, keep_organized=True), grid)
    assert pointcloud2_to_xyz(msg).shape == (11, 3)


def test_encoder_rejects_bad_shapes(xyz):
    with pytest.raises(PointCloud2Error, match='shape'):
        xyz_to_pointcloud2(xyz[:, :2], frame_id='camera')
    with pytest.raises(PointCloud2Error, match='rgb'):
        xyz_to_pointcloud2(xyz, frame_id='camera', rgb=np.zeros((3, 3), dtype=np.uint8))


# -- decoder layouts ------------------------------------------------------------------------------
def test_padded_point_step_like_pcl_xyzrgb(xyz):
    # PCL's PointXYZRGB: x y z at 0/4/8, 4 pad bytes, rgb at 16, 12 pad bytes -> point_step 32.
    dtype = {'names': ['x', 'y', 'z', 'rgb'], 'formats': ['<f4'] * 4, 'offsets': [0, 4, 8, 16],
             'itemsize': 32}
    arr = structured(xyz, dtype=dtype)
    rgb = np.random.default_rng(3).integers(0, 256, size=(50, 3), dtype=np.uint8)
    arr['rgb'] = pack_rgb(rgb)
    msg = make_cloud(arr)
    assert msg.point_step == 32
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), xyz)
    np.testing.assert_array_equal(pointcloud2_to_xyz_rgb(msg)[1], rgb)


def test_fields_out_of_order_and_extra_fields(xyz):
    dtype = {'names': ['intensity', 'y', 'x', 'z', 'ring'],
             'formats': ['<f4', '<f4', '<f4', '<f4', '<u2'], 'offsets': [0, 4, 8, 12, 16],
             'itemsize': 20}
    arr = structured(xyz, dtype=dtype)
    arr['intensity'] = np.arange(50)
    arr['ring'] = np.arange(50) % 16
    msg = make_cloud(arr)
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), xyz)
    fields = read_fields(msg)
    assert set(fields) == {'intensity', 'x', 'y', 'z', 'ring'}
    np.testing.assert_array_equal(fields['ring'], np.arange(50) % 16)
    assert fields['ring'].dtype == np.uint16


def test_float64_coordinates():
    xyz64 = np.random.default_rng(4).normal(size=(30, 3)) * 100
    dtype = {'names': ['x', 'y', 'z'], 'formats': ['<f8'] * 3, 'offsets': [0, 8, 16],
             'itemsize': 24}
    msg = make_cloud(structured(xyz64, dtype=dtype))
    out = pointcloud2_to_xyz(msg)
    assert out.dtype == np.float32
    np.testing.assert_array_equal(out, xyz64.astype(np.float32))
    np.testing.assert_array_equal(read_fields(msg, ['x'])['x'], xyz64[:, 0])


def test_float64_beyond_float32_range_is_kept_at_its_extreme_as_a_marker():
    """A finite FLOAT64 marker (1e300, DBL_MAX) comes back at float32's extreme, as an FLT_MAX
    marker does, so that the registrar refuses or range-gates both alike (as it does for
    float64 arrays); infinite and NaN values are still no points."""
    top = np.finfo(np.float32).max
    xyz64 = np.array([[1e300, 0, 0], [1, 2, 3], [0, -np.finfo(np.float64).max, 1],
                      [np.inf, 0, 0], [np.nan, 1, 1]], dtype=np.float64)
    dtype = {'names': ['x', 'y', 'z'], 'formats': ['<f8'] * 3}
    np.testing.assert_array_equal(pointcloud2_to_xyz(make_cloud(structured(xyz64, dtype=dtype))),
                                  np.array([[top, 0, 0], [1, 2, 3], [0, -top, 1]], np.float32))
    flt_max = make_cloud(structured(np.array([[top, 0, 0], [1, 2, 3]], np.float32),
                                    dtype={'names': ['x', 'y', 'z'], 'formats': ['<f4'] * 3}))
    np.testing.assert_array_equal(pointcloud2_to_xyz(flt_max), [[top, 0, 0], [1, 2, 3]])
    # Organised, big-endian, with row padding: the same points in their places.
    grid = make_cloud(structured(np.vstack([xyz64, [[4, 5, 6]]]), dtype=dtype), height=2,
                      row_pad=5, bigendian=True)
    organised = pointcloud2_to_xyz(grid, keep_organized=True)
    np.testing.assert_array_equal(organised[0], [[top, 0, 0], [1, 2, 3], [0, -top, 1]])
    assert np.isnan(organised[1, :2]).all()
    np.testing.assert_array_equal(organised[1, 2], [4, 5, 6])


def test_int32_utm_coordinates_stay_exact_on_request():
    """INT32 coordinates far out (a UTM map stored as integers) come back as float64, exact,
    as FLOAT64 ones do; float32 would round them to half a metre."""
    xyz = np.array([[500_001, 4_500_003, 7], [500_002, 4_500_011, 9]], dtype=np.int32)
    msg = make_cloud(structured(xyz, dtype={'names': ['x', 'y', 'z'], 'formats': ['<i4'] * 3}))
    wide = pointcloud2_to_xyz(msg, large_as_float64=True)
    assert wide.dtype == np.float64
    np.testing.assert_array_equal(wide, xyz.astype(np.float64))
    assert pointcloud2_to_xyz(msg).dtype == np.float32            # the default, as before


def test_integer_coordinates():
    xyz = np.array([[1, -2, 3], [400, 5, -600]], dtype=np.int16)
    dtype = {'names': ['x', 'y', 'z'], 'formats': ['<i2'] * 3}
    np.testing.assert_array_equal(pointcloud2_to_xyz(make_cloud(structured(xyz, dtype=dtype))),
                                  xyz.astype(np.float32))


def test_big_endian(xyz):
    dtype = {'names': ['x', 'y', 'z', 'rgb'], 'formats': ['<f4', '<f4', '<f4', '<u4'],
             'offsets': [0, 4, 8, 12], 'itemsize': 16}
    arr = structured(xyz, dtype=dtype)
    arr['rgb'] = 0x00102030
    msg = make_cloud(arr, bigendian=True)
    assert msg.is_bigendian
    assert bytes(msg.data[:4]) == np.float32(xyz[0, 0]).byteswap().tobytes()
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), xyz)
    np.testing.assert_array_equal(unpack_rgb(read_fields(msg, ['rgb'])['rgb'])[0], [16, 32, 48])


@pytest.mark.parametrize('bigendian', [False, True])
def test_every_datatype(bigendian):
    codes = ['i1', 'u1', 'i2', 'u2', 'i4', 'u4', 'f4', 'f8']
    names = [f'v_{c}' for c in codes]
    dtype = {'names': ['x', 'y', 'z'] + names, 'formats': ['<f4'] * 3 + ['<' + c for c in codes]}
    arr = np.zeros(4, dtype=np.dtype(dtype))
    for name, code in zip(names, codes):
        info = np.finfo(code) if code[0] == 'f' else np.iinfo(code)
        arr[name] = [info.min, info.max, 0, 1]
    msg = make_cloud(arr, bigendian=bigendian)
    fields = read_fields(msg, names)
    for name, code in zip(names, codes):
        assert fields[name].dtype == np.dtype(code)
        assert fields[name].dtype.isnative
        np.testing.assert_array_equal(fields[name], arr[name])


def test_count_greater_than_one(xyz):
    dtype = np.dtype([('x', '<f4'), ('y', '<f4'), ('z', '<f4'), ('normal', '<f4', (3,))])
    arr = np.zeros(50, dtype=dtype)
    arr['x'], arr['y'], arr['z'] = xyz.T
    arr['normal'] = xyz[::-1]
    msg = make_cloud(arr)
    assert msg.fields[3].count == 3
    assert read_fields(msg, ['normal'])['normal'].shape == (50, 3)
    np.testing.assert_array_equal(read_fields(msg, ['normal'])['normal'], xyz[::-1])
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), xyz)


def test_organised_with_nan_inf_and_row_padding():
    rng = np.random.default_rng(5)
    grid = rng.normal(size=(4, 6, 3)).astype(np.float32)
    grid[0, 0] = np.nan
    grid[1, 3, 2] = np.inf            # a single bad coordinate invalidates the point
    grid[3, 5, 0] = -np.inf
    grid[2, :] = np.nan               # a whole missing row
    dtype = {'names': ['x', 'y', 'z'], 'formats': ['<f4'] * 3, 'offsets': [0, 4, 8],
             'itemsize': 16}
    msg = make_cloud(structured(grid.reshape(-1, 3), dtype=dtype), height=4, row_pad=7,
                     is_dense=True)  # is_dense lies: it must not be trusted
    assert msg.row_step == 6 * 16 + 7
    organised = pointcloud2_to_xyz(msg, keep_organized=True)
    assert organised.shape == (4, 6, 3)
    valid = np.isfinite(grid).all(axis=-1)
    np.testing.assert_array_equal(organised[valid], grid[valid])
    assert np.isnan(organised[~valid]).all()
    flat = pointcloud2_to_xyz(msg)
    np.testing.assert_array_equal(flat, grid[valid])   # row-major order kept
    assert read_fields(msg, ['x'], keep_organized=True)['x'].shape == (4, 6)


def test_nan_only_and_empty_clouds():
    nan = np.full((5, 3), np.nan, dtype=np.float32)
    assert pointcloud2_to_xyz(xyz_to_pointcloud2(nan, frame_id='c')).shape == (0, 3)
    empty = xyz_to_pointcloud2(np.zeros((0, 3), dtype=np.float32), frame_id='c')
    assert (empty.width, len(empty.data)) == (0, 0)
    assert pointcloud2_to_xyz(empty).shape == (0, 3)
    assert pointcloud2_to_xyz(empty, keep_organized=True).shape == (1, 0, 3)
    bare = PointCloud2()  # height = width = 0, no fields at all
    bare.fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                   for i, n in enumerate('xyz')]
    assert pointcloud2_to_xyz(bare).shape == (0, 3)
    # No point but rows of padding: empty; data that no row_step accounts for: malformed.
    padded = PointCloud2(height=2, width=0, point_step=12, row_step=12, fields=bare.fields,
                         data=bytes(24))
    assert pointcloud2_to_xyz(padded).shape == (0, 3)
    padded.data = bytes(36)
    with pytest.raises(PointCloud2Error, match='2 x 0 points but carries 36 data bytes'):
        pointcloud2_to_xyz(padded)
    # A header-only message (no fields either), as some publishers send for "nothing": empty.
    points, colours = pointcloud2_to_xyz_rgb(PointCloud2())
    assert points.shape == (0, 3) and colours is None
    assert pointcloud2_to_xyz(PointCloud2(), keep_organized=True).shape == (0, 0, 3)
    # Its fields are still not there to read.
    with pytest.raises(PointCloud2Error, match='lacks the field'):
        read_fields(PointCloud2(), ['x', 'rgb'])


@pytest.mark.parametrize('layout', [{'point_step': 4_000_000_000},
                                    {'offset': 3_000_000_000}, {'count': 2_000_000_000}])
def test_sizes_beyond_a_c_int_are_malformed_not_an_internal_error(layout):
    """A point_step, offset or count numpy cannot lay out, on a cloud without points (the
    size checks against the data need points): PointCloud2Error, as for any malformation."""
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate('xyz')]
    fields[2].offset = layout.get('offset', 8)
    fields[2].count = layout.get('count', 1)
    msg = PointCloud2(height=1, width=0, point_step=layout.get('point_step', 12), row_step=0,
                      fields=fields)
    with pytest.raises(PointCloud2Error):
        pointcloud2_to_xyz(msg)
    with pytest.raises(PointCloud2Error):
        read_fields(msg)


# -- malformed ------------------------------------------------------------------------------------
def _good(xyz) -> PointCloud2:
    return xyz_to_pointcloud2(xyz, frame_id='camera')


def test_missing_field_names_it(xyz):
    msg = _good(xyz)
    msg.fields = msg.fields[:2]
    with pytest.raises(PointCloud2Error, match='lacks the field.*z.*it has: x, y'):
        pointcloud2_to_xyz(msg)
    with pytest.raises(InputError):
        read_fields(msg, ['z'])


@pytest.mark.parametrize('mutate, match', [
    (lambda m: setattr(m, 'data', bytes(m.data)[:-1]), 'data has 599 bytes, expected'),
    (lambda m: (setattr(m, 'width', 51), setattr(m, 'row_step', 612)), 'expected row_step x'),
    (lambda m: setattr(m, 'point_step', 0), 'point_step must be positive'),
    (lambda m: setattr(m, 'point_step', 8), 'does not fit in point_step 8'),
    (lambda m: setattr(m, 'row_step', 100), 'row_step 100 is smaller'),
    (lambda m: setattr(m.fields[1], 'datatype', 9), 'unknown datatype 9'),
    (lambda m: setattr(m.fields[2], 'name', 'x'), "field 'x' twice"),
    (lambda m: setattr(m.fields[2], 'offset', 10), 'does not fit'),
])
def test_malformed_messages_raise_clear_errors(xyz, mutate, match):
    msg = _good(xyz)
    mutate(msg)
    with pytest.raises(PointCloud2Error, match=match) as info:
        pointcloud2_to_xyz(msg)
    assert isinstance(info.value, InputError) and isinstance(info.value, CrossPCRError)


def test_decoded_arrays_do_not_alias_the_message(xyz):
    msg = _good(xyz)
    fields = read_fields(msg, ['x'])
    fields['x'][:] = 0
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), xyz)


# -- real organised Kinect frames -----------------------------------------------------------------
def _lzf_decompress(src: bytes, size: int) -> bytes:
    """LZF (liblzf) decompression, as PCD binary_compressed uses it."""
    out = bytearray(size)
    i = o = 0
    while i < len(src):
        ctrl = src[i]
        i += 1
        if ctrl < 32:                                   # literal run of ctrl + 1 bytes
            n = ctrl + 1
            out[o:o + n] = src[i:i + n]
            i += n
            o += n
            continue
        n = ctrl >> 5                                   # back reference
        if n == 7:
            n += src[i]
            i += 1
        ref = o - ((ctrl & 0x1F) << 8) - src[i] - 1
        i += 1
        n += 2
        if ref + n <= o:
            out[o:o + n] = out[ref:ref + n]
        else:                                           # overlapping copy, byte by byte
            for k in range(n):
                out[o + k] = out[ref + k]
        o += n
    assert o == size, 'truncated LZF stream'
    return bytes(out)


def read_pcd_raw(path: Path) -> tuple[dict, np.ndarray]:
    """Parse a binary / binary_compressed PCD into its header and an (H, W) structured array
    with the file's own field layout (packed, point_step = sum of field sizes)."""
    raw = path.read_bytes()
    match = re.search(rb'^DATA (\w+)\r?\n', raw, re.M)
    header = {}
    for line in raw[:match.start()].decode('ascii').splitlines():
        if line and not line.startswith('#'):
            key, *values = line.split()
            header[key] = values
    names, sizes = header['FIELDS'], [int(s) for s in header['SIZE']]
    kinds = {'F': 'f', 'U': 'u', 'I': 'i'}
    dtype = np.dtype([(n, '<' + kinds[t] + s) for n, t, s in
                      zip(names, header['TYPE'], header['SIZE'])])
    width, height = int(header['WIDTH'][0]), int(header['HEIGHT'][0])
    count = width * height
    body = raw[match.end():]
    if match.group(1) == b'binary':
        points = np.frombuffer(body[:count * dtype.itemsize], dtype=dtype).copy()
    else:
        assert match.group(1) == b'binary_compressed'
        csize, usize = struct.unpack('<II', body[:8])
        columns = _lzf_decompress(body[8:8 + csize], usize)   # field-major ("SoA") layout
        points = np.empty(count, dtype=dtype)
        start = 0
        for name, size in zip(names, sizes):
            points[name] = np.frombuffer(columns, dtype=dtype[name], count=count, offset=start)
            start += size * count
    return header, points.reshape(height, width)


@pytest.mark.skipif(not KINECT_FILES, reason='real Kinect frames not available')
@pytest.mark.parametrize('path', KINECT_FILES, ids=lambda p: p.stem)
def test_real_kinect_frames_match_open3d(path):
    o3d = pytest.importorskip('open3d')
    header, grid = read_pcd_raw(path)
    height, width = grid.shape
    colour_name = 'rgba' if 'rgba' in grid.dtype.names else 'rgb'
    # The message an OpenNI driver sends: PCL's 32-byte PointXYZRGB layout, organised.
    layout = {'names': ['x', 'y', 'z', 'rgb'], 'formats': ['<f4', '<f4', '<f4', '<u4'],
              'offsets': [0, 4, 8, 16], 'itemsize': 32}
    points = np.zeros((height, width), dtype=np.dtype(layout))
    for axis in 'xyz':
        points[axis] = grid[axis]
    points['rgb'] = grid[colour_name].view(np.uint32)
    msg = make_cloud(points.reshape(-1), height=height, is_dense=True)
    msg.fields[3].datatype = PointField.FLOAT32          # PCL declares packed rgb as FLOAT32

    reference = o3d.io.read_point_cloud(str(path), remove_nan_points=False,
                                        remove_infinite_points=False)
    ref_xyz = np.asarray(reference.points).reshape(height, width, 3).astype(np.float32)
    organised = pointcloud2_to_xyz(msg, keep_organized=True)
    assert organised.shape == (480, 640, 3)
    np.testing.assert_array_equal(organised, ref_xyz)       # NaN positions included
    valid = np.isfinite(ref_xyz).all(axis=-1)
    assert 0 < valid.sum() < height * width                 # really has missing depth

    flat, colours = pointcloud2_to_xyz_rgb(msg)
    np.testing.assert_array_equal(flat, ref_xyz[valid])
    assert not np.isnan(flat).any()
    if reference.has_colors():
        ref_rgb = np.round(np.asarray(reference.colors).reshape(height, width, 3) * 255)
        np.testing.assert_array_equal(colours, ref_rgb[valid].astype(np.uint8))
    # Independent of Open3D: colours equal the file's packed bytes.
    np.testing.assert_array_equal(colours, unpack_rgb(grid[colour_name][valid]))


def test_a_repeated_name_among_the_unwanted_fields_is_left_alone(xyz):
    # PCL writes padding fields all named '_'; only a repeated x, y or z is an error.
    arr = structured(xyz, dtype={'names': ['x', 'y', 'z', 'p', 'q'],
                                 'formats': ['<f4'] * 3 + ['<u4', '<u4']})
    msg = make_cloud(arr)
    msg.fields[3].name = msg.fields[4].name = '_'
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg), xyz)
    assert set(read_fields(msg)) == {'x', 'y', 'z'}
    msg.fields[4].name = 'y'
    with pytest.raises(PointCloud2Error, match="field 'y' twice"):
        pointcloud2_to_xyz(msg)


def test_a_valid_rgba_beside_an_unreadable_rgb_gives_the_colours(xyz):
    packed = np.arange(len(xyz), dtype=np.uint32) * 0x010203
    arr = structured(xyz, dtype={'names': ['x', 'y', 'z', 'rgb', 'rgba'],
                                 'formats': ['<f4'] * 3 + ['<f8', '<u4']})
    arr['rgba'] = packed
    points, colours = pointcloud2_to_xyz_rgb(make_cloud(arr))
    np.testing.assert_array_equal(points, xyz)
    expected = np.stack([(packed >> 16) & 0xFF, (packed >> 8) & 0xFF, packed & 0xFF], axis=1)
    np.testing.assert_array_equal(colours, expected.astype(np.uint8))


@pytest.mark.parametrize('dtype, count', [('<f8', 1), ('u1', 3), ('u1', 4), ('<f4', 2)])
def test_an_unreadable_colour_field_leaves_the_points(xyz, dtype, count):
    arr = structured(xyz, dtype={'names': ['x', 'y', 'z', 'rgb'],
                                 'formats': ['<f4'] * 3 + [(dtype, (count,)) if count > 1
                                                          else dtype]})
    points, colours = pointcloud2_to_xyz_rgb(make_cloud(arr))
    np.testing.assert_array_equal(points, xyz)
    assert colours is None


def test_points_at_the_origin_are_no_returns_on_request(xyz):
    xyz = xyz.copy()
    xyz[[3, 7]] = 0.0
    xyz[9] = [0.0, 0.0, 1.0]          # one zero coordinate is a point
    msg = xyz_to_pointcloud2(xyz, frame_id='lidar', rgb=np.full((50, 3), 9, dtype=np.uint8))
    assert len(pointcloud2_to_xyz(msg)) == 50    # by the message's definition, points
    kept = np.ones(50, bool)
    kept[[3, 7]] = False
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg, drop_origin=True), xyz[kept])
    points, colours = pointcloud2_to_xyz_rgb(msg, drop_origin=True)
    assert len(points) == len(colours) == 48
    organised = pointcloud2_to_xyz(msg, keep_organized=True, drop_origin=True)
    assert np.isnan(organised[0, [3, 7]]).all() and not np.isnan(organised[0, 9]).any()


def test_float64_utm_coordinates_stay_float64_on_request():
    xyz = np.random.default_rng(5).uniform(-5, 5, size=(40, 3)) + [500_123.4, 4_500_567.8, 101.2]
    xyz[3] = np.nan
    msg = make_cloud(structured(xyz, dtype={'names': ['x', 'y', 'z'], 'formats': ['<f8'] * 3}))
    wide = pointcloud2_to_xyz(msg, large_as_float64=True)
    assert wide.dtype == np.float64 and len(wide) == 39
    np.testing.assert_array_equal(wide, np.delete(xyz, 3, axis=0))
    assert pointcloud2_to_xyz(msg).dtype == np.float32            # the default, as before
    near = make_cloud(structured(xyz - [500_000, 4_500_000, 0], dtype={
        'names': ['x', 'y', 'z'], 'formats': ['<f8'] * 3}))
    assert pointcloud2_to_xyz(near, large_as_float64=True).dtype == np.float32


def test_float64_utm_x_and_y_beside_a_float32_z_stay_float64_on_request():
    """A map whose x and y are FLOAT64 (UTM) and whose z is FLOAT32: float32 would round x and
    y to an eighth of a metre or more, so all three come back as float64."""
    xyz = np.random.default_rng(8).uniform(-5, 5, size=(20, 3)) + [500_000.123, 4_500_000.7, 3.0]
    msg = make_cloud(structured(xyz, dtype={'names': ['x', 'y', 'z'],
                                            'formats': ['<f8', '<f8', '<f4']}))
    wide = pointcloud2_to_xyz(msg, large_as_float64=True)
    assert wide.dtype == np.float64
    np.testing.assert_array_equal(wide[:, :2], xyz[:, :2])
    np.testing.assert_array_equal(wide[:, 2], xyz[:, 2].astype(np.float32))
    assert pointcloud2_to_xyz(msg).dtype == np.float32            # the default, as before


def test_utm_points_are_encoded_as_float64_on_request():
    xyz = np.random.default_rng(6).uniform(-5, 5, size=(30, 3)) + [500_123.4, 4_500_567.8, 1.0]
    rgb = np.random.default_rng(7).integers(0, 256, size=(30, 3), dtype=np.uint8)
    msg = xyz_to_pointcloud2(xyz, frame_id='utm', rgb=rgb, large_as_float64=True)
    assert [(f.name, f.offset, f.datatype) for f in msg.fields] == [
        ('x', 0, PointField.FLOAT64), ('y', 8, PointField.FLOAT64), ('z', 16, PointField.FLOAT64),
        ('rgb', 24, PointField.FLOAT32)]
    assert msg.point_step == 28 and len(msg.data) == 28 * 30
    np.testing.assert_array_equal(pointcloud2_to_xyz(msg, large_as_float64=True), xyz)
    points, colours = pointcloud2_to_xyz_rgb(msg)
    np.testing.assert_array_equal(colours, rgb)
    # Without the flag, or near the origin, float32 as before.
    assert xyz_to_pointcloud2(xyz, frame_id='utm').point_step == 12
    assert xyz_to_pointcloud2(xyz - xyz.mean(0), frame_id='m',
                              large_as_float64=True).point_step == 12


def test_a_name_asked_for_twice_is_read_once():
    xyz = np.arange(12, dtype=np.float32).reshape(4, 3)
    msg = xyz_to_pointcloud2(xyz, frame_id='a')
    fields = read_fields(msg, ('x', 'z', 'x'))
    assert list(fields) == ['x', 'z']
    np.testing.assert_array_equal(fields['x'], xyz[:, 0])
    np.testing.assert_array_equal(fields['z'], xyz[:, 2])
