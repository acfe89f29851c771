"""Point cloud and transform files: round trips, hand-written files, real data, bad inputs."""

import json
from pathlib import Path
import struct

import numpy as np
import pytest
import yaml

from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.data import (
    read_point_cloud,
    read_point_cloud_fields,
    read_transform,
    write_point_cloud,
    write_transform,
)
from cross_pcr_ros.data.lzf import lzf_compress, lzf_decompress

DATA = Path(__file__).resolve().parents[1].parent / 'shared' / 'data'
needs_data = pytest.mark.skipif(not DATA.is_dir(), reason='shared data folder not present')


def _cloud(n=500, seed=0):
    rng = np.random.default_rng(seed)
    points = rng.uniform(-5.0, 5.0, size=(n, 3)).astype(np.float32)
    colors = rng.integers(0, 256, size=(n, 3)).astype(np.uint8)
    return points, colors


def _o3d():
    return pytest.importorskip('open3d')


# --- round trips ---------------------------------------------------------------------------

@pytest.mark.parametrize('ext', ['.ply', '.pcd', '.npy', '.xyz', '.txt', '.csv'])
def test_round_trip_points(tmp_path, ext):
    points, _ = _cloud()
    path = tmp_path / f'cloud{ext}'
    write_point_cloud(path, points)
    back = read_point_cloud(path)
    assert back.dtype == np.float32 and back.shape == points.shape and back.flags.c_contiguous
    np.testing.assert_array_equal(back, points)  # float32 survives text at 9 digits


@pytest.mark.parametrize('ext', ['.ply', '.pcd', '.npy', '.xyz', '.csv'])
def test_round_trip_colors(tmp_path, ext):
    points, colors = _cloud()
    path = tmp_path / f'cloud{ext}'
    write_point_cloud(path, points, colors)
    cloud = read_point_cloud_fields(path)
    np.testing.assert_array_equal(cloud.points, points)
    np.testing.assert_array_equal(cloud.point_colors, colors)


def test_float_colors_are_scaled(tmp_path):
    points, colors = _cloud(10)
    write_point_cloud(tmp_path / 'c.ply', points, colors / 255.0)
    np.testing.assert_array_equal(read_point_cloud_fields(tmp_path / 'c.ply').colors, colors)


@pytest.mark.parametrize('data', ['ascii', 'binary', 'binary_compressed'])
def test_round_trip_organised_pcd(tmp_path, data):
    points, colors = _cloud(12 * 9)
    grid = points.reshape(9, 12, 3).copy()
    grid[2, 3] = np.nan
    grid[5, :4] = np.nan
    path = tmp_path / 'frame.pcd'
    write_point_cloud(path, grid, colors.reshape(9, 12, 3), pcd_data=data)
    cloud = read_point_cloud_fields(path)
    assert cloud.organized and (cloud.height, cloud.width) == (9, 12)
    np.testing.assert_array_equal(cloud.xyz, grid)  # NaN positions compare equal
    np.testing.assert_array_equal(cloud.colors, colors.reshape(9, 12, 3))
    flat = read_point_cloud(path)
    assert flat.shape == (9 * 12 - 5, 3)
    np.testing.assert_array_equal(flat, grid[np.isfinite(grid).all(axis=-1)])


def test_npy_keeps_first_three_columns_and_layout(tmp_path):
    table = np.arange(4 * 5 * 7, dtype=np.float64).reshape(4, 5, 7)
    np.save(tmp_path / 'wide.npy', table)
    cloud = read_point_cloud_fields(tmp_path / 'wide.npy')
    assert cloud.organized and cloud.xyz.shape == (4, 5, 3)
    np.testing.assert_array_equal(read_point_cloud(tmp_path / 'wide.npy'),
                                  table[..., :3].reshape(-1, 3).astype(np.float32))
    np.testing.assert_array_equal(cloud.fields['c6'], table[..., 6])


def test_writer_checks_its_inputs(tmp_path):
    points, colors = _cloud(10)
    with pytest.raises(InputError, match='shape'):
        write_point_cloud(tmp_path / 'a.ply', points[:, :2])
    with pytest.raises(InputError, match='colors'):
        write_point_cloud(tmp_path / 'a.ply', points, colors[:5])
    with pytest.raises(InputError, match=r'\[0, 1\]'):
        write_point_cloud(tmp_path / 'a.ply', points, colors * 2.0)
    with pytest.raises(InputError, match='extension'):
        write_point_cloud(tmp_path / 'a.las', points)
    with pytest.raises(InputError, match='data kind'):
        write_point_cloud(tmp_path / 'a.pcd', points, pcd_data='zip')


# --- hand-written files --------------------------------------------------------------------

ASCII_PCD = b"""# .PCD v0.7 - Point Cloud Data file format
VERSION 0.7
FIELDS x y z intensity rgb
SIZE 4 4 4 2 4
TYPE F F F U F
COUNT 1 1 1 1 1
WIDTH 2
HEIGHT 2
VIEWPOINT 0 0 0 1 0 0 0
POINTS 4
DATA ascii
1.0 2.0 3.0 10 4.808e+06
nan nan nan 0 0
-1.5 0.25 7 65535 0
4 5 6 3 2.3509886e-38
"""


def test_ascii_pcd_snippet(tmp_path):
    path = tmp_path / 'snippet.pcd'
    path.write_bytes(ASCII_PCD)
    cloud = read_point_cloud_fields(path)
    assert cloud.organized and cloud.xyz.shape == (2, 2, 3)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [-1.5, 0.25, 7], [4, 5, 6]])
    assert cloud.fields['intensity'].dtype == np.uint16
    assert cloud.fields['intensity'].tolist() == [[10, 0], [65535, 3]]
    # 4.808e+06 is the float whose bits are 0x4A92BA80 -> r, g, b = 0x92, 0xBA, 0x80;
    # 2.3509886e-38 is 0x00FFFFFF (white).
    np.testing.assert_array_equal(cloud.colors[0, 0], [0x92, 0xBA, 0x80])
    np.testing.assert_array_equal(cloud.colors[1, 1], [255, 255, 255])
    np.testing.assert_array_equal(cloud.viewpoint, [0, 0, 0, 1, 0, 0, 0])


def test_binary_pcd_with_padding_and_count(tmp_path):
    # x y z as doubles, a 3-byte padding field '_', a 2-vector normal_xy and a uint8 label.
    record = np.dtype([('x', '<f8'), ('y', '<f8'), ('z', '<f8'), ('_', 'u1', (3,)),
                       ('nxy', '<f4', (2,)), ('label', 'u1')])
    data = np.zeros(3, dtype=record)
    data['x'], data['y'], data['z'] = [1, 2, 3], [4, 5, 6], [7, 8, 9]
    data['nxy'] = [[0.5, 0.25]] * 3
    data['label'] = [1, 2, 3]
    header = (b'VERSION .7\nFIELDS x y z _ nxy label\nSIZE 8 8 8 1 4 1\nTYPE F F F U F U\n'
              b'COUNT 1 1 1 3 2 1\nWIDTH 3\nHEIGHT 1\nPOINTS 3\nDATA binary\n')
    path = tmp_path / 'padded.pcd'
    path.write_bytes(header + data.tobytes())
    cloud = read_point_cloud_fields(path)
    np.testing.assert_array_equal(cloud.points, [[1, 4, 7], [2, 5, 8], [3, 6, 9]])
    assert cloud.fields['nxy'].shape == (3, 2)
    assert cloud.fields['label'].tolist() == [1, 2, 3]
    assert '_' not in cloud.fields and cloud.colors is None


ASCII_PLY = b"""ply
format ascii 1.0
comment hand written
element vertex 3
property float x
property float y
property float z
property uchar red
property uchar green
property uchar blue
property float quality
element face 1
property list uchar int vertex_indices
end_header
0 0 0 255 0 0 0.5
1 0 0 0 255 0 0.25
0 1 0.5 0 0 255 1
3 0 1 2
"""


def test_ascii_ply_snippet(tmp_path):
    path = tmp_path / 'snippet.ply'
    path.write_bytes(ASCII_PLY)
    cloud = read_point_cloud_fields(path)
    np.testing.assert_array_equal(cloud.points, [[0, 0, 0], [1, 0, 0], [0, 1, 0.5]])
    np.testing.assert_array_equal(cloud.colors, [[255, 0, 0], [0, 255, 0], [0, 0, 255]])
    np.testing.assert_allclose(cloud.fields['quality'], [0.5, 0.25, 1.0])


def test_big_endian_ply_after_a_skipped_element(tmp_path):
    header = (b'ply\nformat binary_big_endian 1.0\nelement camera 1\nproperty double fx\n'
              b'element vertex 2\nproperty double x\nproperty double y\nproperty double z\n'
              b'property short tag\nend_header\n')
    body = struct.pack('>d', 525.0) + struct.pack('>dddh', 1, 2, 3, -7) + \
        struct.pack('>dddh', 4, 5, 6, 9)
    path = tmp_path / 'big.ply'
    path.write_bytes(header + body)
    cloud = read_point_cloud_fields(path)
    np.testing.assert_array_equal(cloud.points, [[1, 2, 3], [4, 5, 6]])
    assert cloud.fields['tag'].tolist() == [-7, 9]
    # A comment that names end_header does not end the header.
    commented = header.replace(b'element camera', b'comment the end_header line ends it\n'
                               b'element camera')
    path.write_bytes(commented + body)
    np.testing.assert_array_equal(read_point_cloud_fields(path).points, [[1, 2, 3], [4, 5, 6]])


def test_binary_ply_with_faces_before_the_vertices(tmp_path):
    """A binary element with list properties before the vertices is walked record by record
    (it was refused): faces of 3 and 4 indices and a scalar beside the list."""
    for endian in '<>':
        fmt = 'binary_little_endian' if endian == '<' else 'binary_big_endian'
        header = (f'ply\nformat {fmt} 1.0\nelement face 2\nproperty uchar flags\n'
                  'property list uchar int vertex_indices\nproperty float quality\n'
                  'element vertex 3\nproperty float x\nproperty float y\nproperty float z\n'
                  'end_header\n').encode()
        faces = (struct.pack(endian + 'BB3if', 1, 3, 0, 1, 2, 0.5)
                 + struct.pack(endian + 'BB4if', 0, 4, 0, 1, 2, 0, 0.25))
        vertices = struct.pack(endian + '9f', 1, 2, 3, 4, 5, 6, 7, 8, 9)
        path = tmp_path / f'faces{fmt}.ply'
        path.write_bytes(header + faces + vertices)
        np.testing.assert_array_equal(read_point_cloud_fields(path).points,
                                      [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
        # Cut inside the faces, or inside the vertices: truncated, said.
        for cut in (header + faces[:9], header + faces + vertices[:20]):
            path.write_bytes(cut)
            with pytest.raises(InputError, match='truncated'):
                read_point_cloud_fields(path)
    # Many triangles (read at once as fixed records), and the same with the last face a
    # quad (walked record by record): the vertices after them either way.
    header = (b'ply\nformat binary_little_endian 1.0\nelement face 1000\n'
              b'property list uchar uint vertex_indices\nelement vertex 2\nproperty double x\n'
              b'property double y\nproperty double z\nend_header\n')
    triangle = struct.pack('<B3I', 3, 0, 1, 1)
    vertices = struct.pack('<6d', 1, 2, 3, 4, 5, 6)
    for faces in (triangle * 1000, triangle * 999 + struct.pack('<B4I', 4, 0, 1, 1, 0)):
        path = tmp_path / 'mesh.ply'
        path.write_bytes(header + faces + vertices)
        np.testing.assert_array_equal(read_point_cloud_fields(path).points, [[1, 2, 3], [4, 5, 6]])
    bad = tmp_path / 'badlist.ply'
    bad.write_bytes(b'ply\nformat binary_little_endian 1.0\nelement face 1\n'
                    b'property list float int vertex_indices\nelement vertex 1\n'
                    b'property float x\nproperty float y\nproperty float z\nend_header\n')
    with pytest.raises(InputError, match='an integer count'):
        read_point_cloud_fields(bad)
    # Types of lists that are never walked (after the vertices) are no concern of the reader.
    after = tmp_path / 'after.ply'
    after.write_bytes(b'ply\nformat binary_little_endian 1.0\nelement vertex 1\n'
                      b'property float x\nproperty float y\nproperty float z\n'
                      b'element face 1\nproperty list uchar int64 v\nend_header\n'
                      + struct.pack('<3f', 1, 2, 3) + struct.pack('<B3q', 3, 0, 0, 0))
    np.testing.assert_array_equal(read_point_cloud_fields(after).points, [[1, 2, 3]])


def test_text_cloud_with_comments_commas_and_header(tmp_path):
    path = tmp_path / 'c.txt'
    path.write_text('x,y,z,intensity\n# a comment\n1,2,3,9\n4, 5, 6, 8  # trailing\n\n'
                    '7 8 9 7\n')
    np.testing.assert_array_equal(read_point_cloud(path), [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    # The first three values of each line, however many follow (as the README says); fewer
    # than three is refused with the line's number.
    mixed = tmp_path / 'mixed.xyz'
    mixed.write_text('1 2 3\n4 5 6 7\n8 9 10 1 1\n')
    np.testing.assert_array_equal(read_point_cloud(mixed), [[1, 2, 3], [4, 5, 6], [8, 9, 10]])
    mixed.write_text('1 2 3\n4 5\n')
    with pytest.raises(InputError, match='line 2 has 2 values, at least 3 expected'):
        read_point_cloud(mixed)


# --- LZF and compressed PCD ----------------------------------------------------------------

def test_lzf_hand_made_stream_with_overlapping_copy():
    # Literal 'ab', then copy 7 bytes from 2 back (overlapping): 'ab' + 'ababab' + 'a'.
    stream = bytes([1]) + b'ab' + bytes([(5 << 5) | 0, 1])
    assert lzf_decompress(stream) == b'ababababa'
    # Long match: length code 7 plus an extra byte.
    stream = bytes([0]) + b'z' + bytes([(7 << 5) | 0, 40, 0])
    assert lzf_decompress(stream) == b'z' * (1 + 7 + 40 + 2)


@pytest.mark.parametrize('payload', [b'', b'a', bytes(range(256)) * 40, b'\x7f\xc0\x00\x00' * 5000,
                                     np.random.default_rng(1).bytes(3000)])
def test_lzf_round_trip(payload):
    packed = lzf_compress(payload)
    assert lzf_decompress(packed, len(payload)) == payload


def test_lzf_rejects_corrupt_streams():
    with pytest.raises(ValueError):
        lzf_decompress(bytes([(1 << 5), 5]))  # back-reference before the start
    with pytest.raises(ValueError):
        lzf_decompress(bytes([10]) + b'abc')  # literal run overruns
    with pytest.raises(ValueError):
        lzf_decompress(bytes([0]) + b'a', expected_size=5)


def test_compressed_pcd_written_by_open3d(tmp_path):
    o3d = _o3d()
    points, colors = _cloud(2000, seed=3)
    points[::7] = points[0]  # some repetition so the stream has back-references
    cloud = o3d.geometry.PointCloud(o3d.utility.Vector3dVector(points.astype(np.float64)))
    cloud.colors = o3d.utility.Vector3dVector(colors / 255.0)
    path = tmp_path / 'o3d.pcd'
    assert o3d.io.write_point_cloud(str(path), cloud, compressed=True)
    assert b'binary_compressed' in path.read_bytes()[:400]
    ours = read_point_cloud_fields(path)
    np.testing.assert_array_equal(ours.points, points)
    np.testing.assert_array_equal(ours.point_colors, colors)


def test_compressed_pcd_read_by_open3d(tmp_path):
    o3d = _o3d()
    points, colors = _cloud(1500, seed=4)
    path = tmp_path / 'ours.pcd'
    write_point_cloud(path, points, colors, pcd_data='binary_compressed')
    theirs = o3d.io.read_point_cloud(str(path))
    np.testing.assert_array_equal(np.asarray(theirs.points, dtype=np.float32), points)
    np.testing.assert_allclose(np.asarray(theirs.colors) * 255.0, colors, atol=1e-6)


# --- real files ----------------------------------------------------------------------------

@needs_data
def test_real_npy():
    path = DATA / '3dmatch' / 'geotransformer_demo' / 'src.npy'
    points = read_point_cloud(path)
    np.testing.assert_array_equal(points, np.load(path)[:, :3].astype(np.float32))
    assert points.shape == (15953, 3)


@needs_data
def test_real_ply_matches_open3d():
    o3d = _o3d()
    path = DATA / 'lidar' / 'small_gicp' / 'source.ply'
    cloud = read_point_cloud_fields(path)
    reference = np.asarray(o3d.io.read_point_cloud(str(path)).points, dtype=np.float32)
    np.testing.assert_array_equal(cloud.points, reference)
    assert 'scalar_intensity' in cloud.fields


@needs_data
@pytest.mark.parametrize('name', sorted(p.name for p in (DATA / 'kinect' / 'pcl').glob('*.pcd'))
                         if (DATA / 'kinect' / 'pcl').is_dir() else [])
def test_real_kinect_pcd_matches_open3d(name):
    o3d = _o3d()
    path = DATA / 'kinect' / 'pcl' / name
    cloud = read_point_cloud_fields(path)
    assert cloud.organized and cloud.xyz.shape == (480, 640, 3)
    assert cloud.colors is not None
    reference = o3d.io.read_point_cloud(str(path), remove_nan_points=True,
                                        remove_infinite_points=True)
    points = cloud.points
    assert points.shape[0] == len(reference.points)
    assert 0 < points.shape[0] < 640 * 480  # real frames have missing depth
    np.testing.assert_array_equal(points, np.asarray(reference.points, dtype=np.float32))
    np.testing.assert_allclose(cloud.point_colors, np.asarray(reference.colors) * 255.0,
                               atol=1e-6)
    np.testing.assert_array_equal(read_point_cloud(path), points)


@needs_data
@pytest.mark.parametrize('relative', ['lidar/small_gicp/T_target_source.txt',
                                      '3dmatch/redkitchen_21_34/T_21_34.txt',
                                      '3dmatch/geotransformer_demo/gt.npy'])
def test_real_transforms(relative):
    T = read_transform(DATA / relative)
    assert T.shape == (4, 4) and T.dtype == np.float64
    np.testing.assert_allclose(T[:3, :3].T @ T[:3, :3], np.eye(3), atol=1e-3)
    # The numbers of the file, read by numpy itself.
    path = DATA / relative
    raw = np.load(path) if path.suffix == '.npy' else np.loadtxt(path)
    np.testing.assert_array_equal(T, np.asarray(raw, np.float64).reshape(4, 4))


# --- transforms ----------------------------------------------------------------------------

def _rigid(seed=0):
    rng = np.random.default_rng(seed)
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    q *= np.sign(np.linalg.det(q))
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = q, rng.normal(size=3)
    return T


def test_upper_case_npy_names_are_written_as_given(tmp_path):
    """numpy appends .npy to a name that does not end in a lower-case .npy."""
    points, _ = _cloud(20)
    write_point_cloud(tmp_path / 'cloud.NPY', points)
    write_transform(tmp_path / 'T.NPY', _rigid())
    assert sorted(p.name for p in tmp_path.iterdir()) == ['T.NPY', 'cloud.NPY']
    np.testing.assert_array_equal(read_point_cloud(tmp_path / 'cloud.NPY'), points)


def test_a_failed_whole_write_names_its_file_and_keeps_the_old_one(tmp_path):
    """A write cut short (here by a file size limit) leaves the old file and says which."""
    import subprocess
    import sys

    path = tmp_path / 'out.yaml'
    path.write_text('old\n')
    code = ('import resource, sys\n'
            'resource.setrlimit(resource.RLIMIT_FSIZE, (1024, 1024))\n'
            'from cross_pcr_ros.data.io import write_text_whole\n'
            'try:\n'
            '    write_text_whole(sys.argv[1], "x" * 100000)\n'
            'except OSError as exc:\n'
            '    print(exc.filename)\n')
    out = subprocess.run([sys.executable, '-c', code, str(path)], capture_output=True, text=True,
                         cwd=Path(__file__).resolve().parents[1], timeout=60)
    assert out.stdout.strip() == str(path), out.stderr
    assert path.read_text() == 'old\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['out.yaml']


@pytest.mark.parametrize('name', ['T.txt', 'T.npy', 'T_gt.log'])
def test_transform_round_trip(tmp_path, name):
    T = _rigid()
    write_transform(tmp_path / name, T)
    np.testing.assert_array_equal(read_transform(tmp_path / name), T)


def test_transform_text_forms(tmp_path):
    path = tmp_path / 'T.txt'
    path.write_text('# ground truth\n1, 0, 0, 1\n0 1 0 2\n0 0 1 3  # z\n0 0 0 1')
    np.testing.assert_array_equal(read_transform(path)[:3, 3], [1, 2, 3])


@pytest.mark.parametrize('text, message', [
    ('2 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n', 'orthonormal'),
    ('-1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n', 'determinant'),
    ('1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 1 1\n', 'last row'),
    ('1 0 0 0\n0 1 0 0\n0 0 1 0\n', '4 rows of 4'),
    ('1 0 0\n0 1 0\n0 0 1\n0 0 0\n', '4 rows of 4'),
    ('1 0 0 0\n0 1 0 0\n0 0 1 x\n0 0 0 1\n', 'non-numeric'),
    ('1 0 0 0\n0 1 0 0\n0 0 1 nan\n0 0 0 1\n', 'non-finite'),
])
def test_bad_transforms(tmp_path, text, message):
    path = tmp_path / 'T.txt'
    path.write_text(text)
    with pytest.raises(InputError, match=message) as info:
        read_transform(path)
    assert str(path) in str(info.value)


def test_transforms_from_the_json_and_yaml_the_cli_writes(tmp_path):
    """A register result, an evaluate record, a calibrate extrinsic and a bare list are read
    as the transform they hold; they used to be refused as rows of the wrong width."""
    from cross_pcr_ros.core.extrinsics import extrinsic_yaml

    T = _rigid(2)
    (tmp_path / 'result.json').write_text(json.dumps({'T_target_source': T.tolist(),
                                                      'fitness': 0.9}))
    (tmp_path / 'list.json').write_text(json.dumps(T.tolist()))
    (tmp_path / 'extrinsic.yaml').write_text(extrinsic_yaml(T, 'lidar', 'camera'))
    (tmp_path / 'list.yml').write_text(yaml.safe_dump(T.tolist()))
    for name in ('result.json', 'list.json', 'list.yml'):
        np.testing.assert_array_equal(read_transform(tmp_path / name), T)
    # The extrinsic's matrix is written to 9 digits.
    np.testing.assert_allclose(read_transform(tmp_path / 'extrinsic.yaml'), T, atol=1e-8)
    for name, text, message in (('e.yaml', '', 'an empty document'),
                                ('n.yaml', 'matrix:\n', 'matrix is null, no transform'),
                                ('d.yaml', 'matrix: 2001-13-45\n', 'not a 4 x 4 list')):
        (tmp_path / name).write_text(text)
        with pytest.raises(InputError, match=message):
            read_transform(tmp_path / name)
    for text, message in (('{"T_target_source": null}', 'registration it comes from failed'),
                          ('{"fitness": 1}', 'found the keys fitness'),
                          ('{"matrix": [[1, 0], [0, 1]]}', '4 x 4'),
                          ('{"matrix": [[1, 0, 0, 0], [0, 1]]}', 'not a 4 x 4 list'),
                          ('[1, 2', 'not valid JSON'),
                          # text and booleans are not numbers (they were read as 1.0 and 0.0)
                          (json.dumps({'matrix': [[str(v) for v in row] for row in
                                                  np.eye(4).tolist()]}), 'holds text'),
                          (json.dumps({'matrix': (np.eye(4) > 0).tolist()}), 'holds booleans'),
                          (json.dumps({'matrix': [[True, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0],
                                                  [0, 0, 0, 1]]}), 'holds booleans')):
        (tmp_path / 'bad.json').write_text(text)
        with pytest.raises(InputError, match=message):
            read_transform(tmp_path / 'bad.json')
    (tmp_path / 'bad.yaml').write_text('matrix: [1, 2\n')
    with pytest.raises(InputError, match='not valid YAML'):
        read_transform(tmp_path / 'bad.yaml')
    rounded = tmp_path / 'rounded.txt'
    np.savetxt(rounded, np.round(_rigid(3), 2))
    with pytest.raises(InputError, match='rounded to 3 decimals'):
        read_transform(rounded)


def test_transform_tolerance_and_writer_check(tmp_path):
    T = _rigid(1)
    T[:3, :3] *= 1.0 + 2e-4  # within 1e-3
    write_transform(tmp_path / 'ok.txt', T)
    read_transform(tmp_path / 'ok.txt')
    with pytest.raises(InputError, match='4 x 4'):
        write_transform(tmp_path / 'bad.txt', np.eye(3))
    np.save(tmp_path / 'bad.npy', np.eye(3))
    with pytest.raises(InputError, match='4 x 4'):
        read_transform(tmp_path / 'bad.npy')
    with pytest.raises(InputError, match='no such file'):
        read_transform(tmp_path / 'missing.txt')


# --- bad point clouds ----------------------------------------------------------------------

def _raises(path, message):
    with pytest.raises(InputError, match=message) as info:
        read_point_cloud(path)
    assert str(path) in str(info.value)


def test_missing_file_and_unknown_extension(tmp_path):
    _raises(tmp_path / 'missing.pcd', 'no such file')
    (tmp_path / 'cloud.las').write_bytes(b'LASF')
    _raises(tmp_path / 'cloud.las', 'extension')
    _raises(tmp_path / 'noext', 'extension')
    (tmp_path / 'dir.ply').mkdir()
    _raises(tmp_path / 'dir.ply', 'directory')


def test_empty_clouds(tmp_path):
    (tmp_path / 'empty.xyz').write_text('# nothing\n')
    _raises(tmp_path / 'empty.xyz', 'no finite points')
    write_point_cloud(tmp_path / 'nan.pcd', np.full((4, 3), np.nan, np.float32))
    _raises(tmp_path / 'nan.pcd', 'no finite points')
    write_point_cloud(tmp_path / 'zero.ply', np.zeros((0, 3), np.float32))
    _raises(tmp_path / 'zero.ply', 'no finite points')


def test_wrong_shapes_and_types(tmp_path):
    np.save(tmp_path / 'flat.npy', np.zeros((10, 2)))
    _raises(tmp_path / 'flat.npy', 'C >= 3')
    np.save(tmp_path / 'vec.npy', np.zeros(9))
    _raises(tmp_path / 'vec.npy', 'C >= 3')
    np.save(tmp_path / 'str.npy', np.array([['a', 'b', 'c']]))
    _raises(tmp_path / 'str.npy', 'numeric')
    (tmp_path / 'two.xyz').write_text('1 2 3\n4 5\n')
    _raises(tmp_path / 'two.xyz', 'line 2')
    (tmp_path / 'junk.npy').write_bytes(b'not an array')
    _raises(tmp_path / 'junk.npy', 'npy')


def test_malformed_pcd_and_ply(tmp_path):
    points, _ = _cloud(20)
    write_point_cloud(tmp_path / 'good.pcd', points)
    raw = (tmp_path / 'good.pcd').read_bytes()
    (tmp_path / 'truncated.pcd').write_bytes(raw[:-10])
    _raises(tmp_path / 'truncated.pcd', 'binary data holds')
    (tmp_path / 'nodata.pcd').write_bytes(raw.split(b'DATA')[0])
    _raises(tmp_path / 'nodata.pcd', 'no DATA')
    (tmp_path / 'mismatch.pcd').write_bytes(raw.replace(b'POINTS 20', b'POINTS 21'))
    _raises(tmp_path / 'mismatch.pcd', 'does not match')
    (tmp_path / 'kind.pcd').write_bytes(raw.replace(b'DATA binary', b'DATA zip'))
    _raises(tmp_path / 'kind.pcd', 'DATA kind')
    (tmp_path / 'noz.pcd').write_bytes(ASCII_PCD.replace(b'FIELDS x y z', b'FIELDS x y w'))
    _raises(tmp_path / 'noz.pcd', "no 'z' field")
    write_point_cloud(tmp_path / 'c.pcd', points, pcd_data='binary_compressed')
    raw = (tmp_path / 'c.pcd').read_bytes()
    (tmp_path / 'corrupt.pcd').write_bytes(raw[:-20])
    _raises(tmp_path / 'corrupt.pcd', 'truncated')
    (tmp_path / 'bad.ply').write_bytes(b'solid cube\n')
    _raises(tmp_path / 'bad.ply', 'not a PLY')
    (tmp_path / 'noy.ply').write_bytes(ASCII_PLY.replace(b'property float y', b'property float w'))
    _raises(tmp_path / 'noy.ply', "no 'y' property")
    write_point_cloud(tmp_path / 'short.ply', points)
    (tmp_path / 'short.ply').write_bytes((tmp_path / 'short.ply').read_bytes()[:-5])
    _raises(tmp_path / 'short.ply', 'truncated')


# --- what real writers put in files (PCL, PDAL, hand-made headers) -------------------------

def _pcd(tmp_path, name, header, body):
    path = tmp_path / name
    path.write_bytes(header + body)
    return path


def test_ascii_pcd_rgb_as_pcl_writes_it(tmp_path):
    # PCL's ascii writer stores a float rgb as the integer 0xAARRGGBB (TYPE stays F):
    # 4294901760 is 0xFFFF0000 (opaque red), 4278190335 0xFF0000FF (opaque blue); 'nan'
    # carries no bits (black); a decimal with an exponent is the float holding the bits
    # (0x4A92BA80, as older writers put it).
    header = (b'VERSION .7\nFIELDS x y z rgb\nSIZE 4 4 4 4\nTYPE F F F F\nCOUNT 1 1 1 1\n'
              b'WIDTH 4\nHEIGHT 1\nPOINTS 4\nDATA ascii\n')
    body = b'0 0 0 4294901760\n1 0 0 4278190335\n2 0 0 nan\n3 0 0 4.808e+06\n'
    cloud = read_point_cloud_fields(_pcd(tmp_path, 'rgb.pcd', header, body))
    np.testing.assert_array_equal(cloud.colors, [[255, 0, 0], [0, 0, 255], [0, 0, 0],
                                                 [0x92, 0xBA, 0x80]])


def test_ascii_pcd_integers_keep_every_digit_and_their_range(tmp_path):
    header = (b'VERSION .7\nFIELDS x y z t ring\nSIZE 4 4 4 8 1\nTYPE F F F U U\n'
              b'COUNT 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n')
    body = b'1 2 3 1700000000123456789 7\n4 5 6 18446744073709551615 255\n'
    cloud = read_point_cloud_fields(_pcd(tmp_path, 'stamps.pcd', header, body))
    assert cloud.fields['t'].dtype == np.uint64
    assert cloud.fields['t'].tolist() == [1700000000123456789, 2 ** 64 - 1]
    assert cloud.fields['ring'].tolist() == [7, 255]
    _raises(_pcd(tmp_path, 'wrap.pcd', header, body.replace(b' 255\n', b' 300\n')),
            "field 'ring' has a value outside the range of its type uint8")
    _raises(_pcd(tmp_path, 'nan.pcd', header, body.replace(b' 7\n', b' nan\n')),
            "field 'ring' has a value that is not an integer")
    _raises(_pcd(tmp_path, 'text.pcd', header, body.replace(b'1 2 3', b'1 two 3')),
            "field 'y' has a value that is not a number")


@pytest.mark.parametrize('line, message', [
    (b'WIDTH\n', 'WIDTH must be one non-negative integer, not nothing'),
    (b'WIDTH -1\n', 'WIDTH must be one non-negative integer, not -1'),
    (b'WIDTH 2 3\n', 'WIDTH must be one non-negative integer'),
])
def test_pcd_counts_must_be_single_non_negative_integers(tmp_path, line, message):
    header = (b'VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n' + line
              + b'HEIGHT 1\nPOINTS 2\nDATA binary\n')
    _raises(_pcd(tmp_path, 'counts.pcd', header, bytes(24)), message)
    header = header.replace(line, b'WIDTH 2\n').replace(b'POINTS 2', b'POINTS -1')
    _raises(_pcd(tmp_path, 'points.pcd', header, bytes(24)), 'POINTS must be one non-negative')


def test_pcd_coordinates_with_count_and_a_header_without_final_newline(tmp_path):
    header = (b'VERSION .7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 3 1 1\nWIDTH 1\n'
              b'HEIGHT 1\nPOINTS 1\nDATA ascii\n')
    _raises(_pcd(tmp_path, 'count.pcd', header, b'1 2 3 4 5\n'),
            "field 'x' has COUNT 3 \\(a coordinate must have COUNT 1\\)")
    # A cloud of no points whose DATA line ends the file without a newline: the header is
    # whole, so the complaint is about the empty cloud, not a missing DATA line.
    empty = header.replace(b'COUNT 3 1 1', b'COUNT 1 1 1').replace(b'WIDTH 1', b'WIDTH 0')
    empty = empty.replace(b'POINTS 1', b'POINTS 0').rstrip(b'\n')
    _raises(_pcd(tmp_path, 'empty.pcd', empty, b''), 'no finite points')


def test_a_cloud_passed_as_a_transform_is_refused_in_one_short_line(tmp_path):
    """`--init cloud.xyz` listed the width of every row (3 MB on one line for 1M points); a
    binary PCD was 'an empty cell' at some line."""
    big = tmp_path / 'cloud.xyz'
    np.savetxt(big, np.random.default_rng(0).uniform(size=(20_000, 3)))
    with pytest.raises(InputError, match='more than 64 KiB of text') as caught:
        read_transform(big)
    assert len(str(caught.value)) < 300
    small = tmp_path / 'cloud.txt'
    np.savetxt(small, np.zeros((50, 3)))
    with pytest.raises(InputError, match=r'50 rows, the first of \[3, 3, 3, 3\]') as caught:
        read_transform(small)
    assert len(str(caught.value)) < 300
    points, colors = _cloud(100)
    for name in ('c.pcd', 'c.ply'):
        write_point_cloud(tmp_path / name, points, colors)
        with pytest.raises(InputError, match='a point cloud file, not a 4 x 4 transform'):
            read_transform(tmp_path / name)
    binary = tmp_path / 'T.bin'
    binary.write_bytes(b'1 0 0 0\x00\x01')
    with pytest.raises(InputError, match='binary content'):
        read_transform(binary)


def test_six_columns_are_colours_only_when_they_can_be(tmp_path):
    """x y z r g b in 0-255 are colours; x y z nx ny nz of axis-aligned surfaces (all 0 or 1)
    were read as colours too."""
    path = tmp_path / 'c.txt'
    path.write_text('1 2 3 0 0 1\n4 5 6 1 0 0\n')
    assert read_point_cloud_fields(path).colors is None
    np.save(tmp_path / 'n.npy', np.array([[1, 2, 3, 0, 1, 0.0]]))
    assert read_point_cloud_fields(tmp_path / 'n.npy').colors is None
    path.write_text('1 2 3 0 0 255\n4 5 6 10 0 0\n')
    np.testing.assert_array_equal(read_point_cloud_fields(path).colors, [[0, 0, 255], [10, 0, 0]])
    path.write_text('1 2 3 0 0.5 1\n')   # unit normals with a fraction: no colours either
    assert read_point_cloud_fields(path).colors is None


def test_pcd_separate_colour_channels(tmp_path):
    header = (b'VERSION .7\nFIELDS x y z r g b\nSIZE 4 4 4 1 1 1\nTYPE F F F U U U\n'
              b'COUNT 1 1 1 1 1 1\nWIDTH 2\nHEIGHT 1\nPOINTS 2\nDATA ascii\n')
    cloud = read_point_cloud_fields(_pcd(tmp_path, 'rgb3.pcd', header,
                                         b'0 0 0 255 128 0\n1 1 1 0 0 9\n'))
    np.testing.assert_array_equal(cloud.colors, [[255, 128, 0], [0, 0, 9]])


def test_ply_colours_of_other_widths(tmp_path):
    def ply(kind, values):
        header = ('ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n'
                  f'property float z\nproperty {kind} red\nproperty {kind} green\n'
                  f'property {kind} blue\nend_header\n')
        path = tmp_path / f'{kind}.ply'
        path.write_text(header + '\n'.join(f'0 0 {i} ' + ' '.join(map(str, v))
                                           for i, v in enumerate(values)) + '\n')
        return read_point_cloud_fields(path).colors

    # 16-bit colour (PDAL writes a LAS file's so): 65535 is full scale, not a wrap to 255.
    np.testing.assert_array_equal(ply('ushort', [[65535, 32768, 256], [0, 257, 65280]]),
                                  [[255, 128, 1], [0, 1, 254]])
    np.testing.assert_array_equal(ply('int', [[255, 7, 0], [1, 2, 3]]), [[255, 7, 0], [1, 2, 3]])
    # 8-bit values in 16-bit channels (no value above 255) are taken as they are.
    np.testing.assert_array_equal(ply('ushort', [[255, 7, 0], [1, 2, 3]]),
                                  [[255, 7, 0], [1, 2, 3]])
    # Integers that are no 8-bit colour leave the cloud uncoloured instead of wrapping.
    assert ply('int', [[300, 0, 0], [-1, 2, 3]]) is None


def test_malformed_ply_headers_and_rows(tmp_path):
    def header(*properties, count=2):
        return ('ply\nformat ascii 1.0\n' + f'element vertex {count}\n'
                + ''.join(f'property {p}\n' for p in properties) + 'end_header\n')

    xyz = ('float x', 'float y', 'float z')
    cases = [
        (header(*xyz, 'int64 t'), "PLY property type 'int64' is unknown"),
        ('ply\nformat ascii 1.0\nproperty float x\nend_header\n', 'property before any element'),
        (header(*xyz, 'float x'), "has two properties called 'x'"),
        (header(*xyz, count=-1) + '1 2 3\n', "element 'vertex' has a negative count"),
        # Rows of the wrong width that add up to the right total are still caught.
        (header(*xyz) + '1 2\n3 4 5 6\n', 'vertex 0 has 2 values, 3 expected'),
    ]
    for i, (text, message) in enumerate(cases):
        path = tmp_path / f'bad{i}.ply'
        path.write_text(text)
        _raises(path, message)
    # A blank line after end_header holds no vertex.
    path = tmp_path / 'blank.ply'
    path.write_text(header(*xyz) + '\n1 2 3\n4 5 6\n')
    np.testing.assert_array_equal(read_point_cloud(path), [[1, 2, 3], [4, 5, 6]])
    binary = header(*xyz, 'float x').replace('ascii', 'binary_little_endian').encode()
    (tmp_path / 'twice.ply').write_bytes(binary + bytes(32))
    _raises(tmp_path / 'twice.ply', "two properties called 'x'")


# --- text formats a user's tools write -------------------------------------------------------

def test_ascii_ply_integers_out_of_range_or_fractional_are_refused(tmp_path):
    header = (b'ply\nformat ascii 1.0\nelement vertex 2\nproperty float x\nproperty float y\n'
              b'property float z\nproperty int label\nproperty uchar red\nproperty uchar green\n'
              b'property uchar blue\nend_header\n')
    path = tmp_path / 'labels.ply'
    path.write_bytes(header + b'1 2 3 7 0 128 255\n4 5 6 -2147483648 1 2 3\n')
    cloud = read_point_cloud_fields(path)
    assert cloud.fields['label'].tolist() == [7, -2147483648]     # the type's whole range
    for row, name in ((b'4 5 6 3000000000 1 2 3\n', 'label'), (b'4 5 6 nan 1 2 3\n', 'label'),
                      (b'4 5 6 1.5 1 2 3\n', 'label'), (b'4 5 6 8 1 300 3\n', 'green'),
                      (b'4 5 6 8 1 2 -1\n', 'blue')):
        path.write_bytes(header + b'1 2 3 7 0 128 255\n' + row)
        with pytest.raises(InputError, match=f"property '{name}' .*not an integer of type"):
            read_point_cloud_fields(path)


def test_ascii_pcd_is_read_line_by_line(tmp_path):
    header = (b'# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 4 4 4\nTYPE F F F\nCOUNT 1 1 1\n'
              b'WIDTH 3\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 3\nDATA ascii\n')
    path = tmp_path / 'lines.pcd'
    path.write_bytes(header + b'1 2 3\r\n\r\n4 5 6\r\n7 8 9\r\n')   # CRLF and a blank line
    np.testing.assert_array_equal(read_point_cloud(path), [[1, 2, 3], [4, 5, 6], [7, 8, 9]])
    # A value too many or too few on one line shifted every later point before.
    for body, point, count in ((b'1 2 3\n4 5 6 99\n7 8 9\n', 1, 4),
                               (b'1 2 3\n4 5\n7 8 9\n10 11 12\n', 1, 2)):
        path.write_bytes(header + body)
        with pytest.raises(InputError, match=f'point {point} has {count} values, 3 expected'):
            read_point_cloud(path)
    path.write_bytes(header + b'1 2 3\n4 5 6\n')
    with pytest.raises(InputError, match='2 point lines, 3 expected'):
        read_point_cloud(path)


def test_text_cloud_with_decimal_commas_byte_order_mark_and_empty_cells(tmp_path):
    path = tmp_path / 'export.csv'
    path.write_text('x;y;z\n1,5;2,5;3,5\n4,25;5,75;6,125\n', encoding='utf-8')
    np.testing.assert_array_equal(read_point_cloud(path), [[1.5, 2.5, 3.5], [4.25, 5.75, 6.125]])
    path.write_text('\ufeff1.5,2.5,3.5\n4,5,6\n7,8,9\n', encoding='utf-8')
    np.testing.assert_array_equal(read_point_cloud(path), [[1.5, 2.5, 3.5], [4, 5, 6], [7, 8, 9]])
    for text, line in (('1,2,3,10,20,30\n4,5,6,,20,30\n', 2), (',1,2,3\n', 1),
                       ('1;2;3\r\r;4;5\r', 3)):   # inside a line, at its start; CR line ends
        path.write_bytes(text.encode())
        with pytest.raises(InputError, match=f'line {line} has an empty cell'):
            read_point_cloud(path)
    path.write_text('1.5;2,5;3\n')
    with pytest.raises(InputError, match='line 1 .*cannot tell which is the decimal mark'):
        read_point_cloud(path)
    # Separated by tabs or spaces, with decimal commas (a tab-delimited export of such a
    # locale): read as (1, 5, 2) before, with colours (5, 3, 5).
    for sep in ('\t', ' ', '  '):
        path.write_text(f'x{sep}y{sep}z\n1,5{sep}2,5{sep}3,5\n-4,25{sep}5{sep}6,125e1\n')
        np.testing.assert_array_equal(read_point_cloud(path),
                                      [[1.5, 2.5, 3.5], [-4.25, 5, 61.25]])
    # A whole number among them, or an index column before them, was not recognised.
    for text, row in (('1,5 2 3,5\n', [1.5, 2, 3.5]), ('1 0,5 2,5 3,5\n', [1, 0.5, 2.5]),
                      ('7\t8\t0,25\n', [7, 8, 0.25])):
        path.write_text(text)
        np.testing.assert_array_equal(read_point_cloud(path)[0], row)
    path.write_text('1,5 2,5 3,5\n4.5 5.5 6.5\n')
    with pytest.raises(InputError, match='line 1 .*decimal commas.*cannot tell'):
        read_point_cloud(path)
    # Comma-separated with blanks after the commas stays comma-separated.
    path.write_text('1, 2, 3\n4.5, 5, 6\n')
    np.testing.assert_array_equal(read_point_cloud(path), [[1, 2, 3], [4.5, 5, 6]])
    # Empty cells at the end of a line shift nothing (a spreadsheet pads short rows so); a
    # semicolon that ends comma-separated lines, or a semicolon header over them, changes no
    # decimal mark.
    for text in ('1,2,3;\n4,5,6;\n', '1,2,3,,\r\n4,5,6\r\n', 'x;y;z\n1,2,3\n4,5,6\n',
                 '1;2;3;;\n4;5;6\n'):
        path.write_bytes(text.encode())
        np.testing.assert_array_equal(read_point_cloud(path)[-1], [4, 5, 6])
    path.write_text('x;y;z;r;g\n1,5;2;3;;\n4;5;6\n')
    np.testing.assert_array_equal(read_point_cloud(path), [[1.5, 2, 3], [4, 5, 6]])
    transform = tmp_path / 'T.txt'
    transform.write_text('\ufeff1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n', encoding='utf-8')
    np.testing.assert_array_equal(read_transform(transform), np.eye(4))


def test_lzf_stops_as_soon_as_the_output_outgrows_the_expected_size():
    # One literal byte, then 50 back-references that repeat it 264 times each: stopped at the
    # first when 10 bytes are expected.
    stream = bytes([0]) + b'z' + bytes([(7 << 5) | 0, 255, 0]) * 50
    assert len(lzf_decompress(stream)) == 1 + 50 * 264
    with pytest.raises(ValueError, match='more than the 10 bytes expected'):
        lzf_decompress(stream, expected_size=10)


def test_a_text_output_is_the_old_file_or_the_new_one_never_half(tmp_path, monkeypatch):
    from cross_pcr_ros.data import io as io_module

    path = tmp_path / 'result.json'
    path.write_text('{"old": true}\n')

    class FailingHandle:
        """A file whose write stops half way, as a full disk does."""

        def __init__(self, real):
            self._real = real

        def __enter__(self):
            return self

        def __exit__(self, *exc):
            self._real.close()
            return False

        def write(self, text):
            self._real.write(text[:len(text) // 2])
            raise OSError(28, 'No space left on device')

    real_open = open
    monkeypatch.setattr(io_module, 'open', lambda p, mode='r', *a, **k:
                        FailingHandle(real_open(p, mode, *a, **k)), raising=False)
    with pytest.raises(OSError, match='No space left'):
        io_module.write_text_whole(path, '{"new": true, "padding": "' + 'x' * 1000 + '"}\n')
    assert path.read_text() == '{"old": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['result.json']
    monkeypatch.undo()
    io_module.write_text_whole(path, '{"new": true}\n')
    assert path.read_text() == '{"new": true}\n'
    assert sorted(p.name for p in tmp_path.iterdir()) == ['result.json']


@pytest.mark.parametrize('name', ['map.ply', 'map.pcd', 'map.npy', 'map.xyz', 'map.csv',
                                  'ascii.pcd', 'packed.pcd'])
@pytest.mark.parametrize('coloured', [False, True])
def test_utm_coordinates_are_written_in_float64_and_read_back_exactly(tmp_path, name, coloured):
    """A float64 map in UTM (500 km, 4500 km): float32 would round it by up to 0.25 m. Every
    format writes it in float64 and reads it back to the bit; near the origin, float32 as
    before."""
    rng = np.random.default_rng(11)
    xyz = rng.uniform(-20, 20, (200, 3)) + [500_123.456, 4_500_789.012, 105.5]
    rgb = rng.integers(0, 256, (200, 3), dtype=np.uint8) if coloured else None
    kind = {'ascii.pcd': 'ascii', 'packed.pcd': 'binary_compressed'}.get(name, 'binary')
    path = tmp_path / name
    write_point_cloud(path, xyz, rgb, pcd_data=kind)
    cloud = read_point_cloud_fields(path)
    assert cloud.xyz.dtype == np.float64
    np.testing.assert_array_equal(cloud.xyz, xyz)
    np.testing.assert_array_equal(read_point_cloud(path), xyz)
    if coloured:
        np.testing.assert_array_equal(cloud.colors, rgb)
    near = tmp_path / ('near-' + name)
    write_point_cloud(near, xyz - xyz.mean(axis=0), rgb, pcd_data=kind)
    back = read_point_cloud(near)
    assert back.dtype == np.float32
    np.testing.assert_array_equal(back, (xyz - xyz.mean(axis=0)).astype(np.float32))


def test_integer_utm_coordinates_are_written_exactly(tmp_path):
    # millimetres in UTM: beyond 2^24, where float32 no longer holds every integer
    xyz = np.array([[500_123_457, 4_500_789_013, 105_001], [500_124_459, 4_500_790_011, 106_003]]
                   * 5, dtype=np.int64)
    write_point_cloud(tmp_path / 'map.ply', xyz)
    np.testing.assert_array_equal(read_point_cloud(tmp_path / 'map.ply'), xyz)
    with pytest.raises(InputError, match='real numbers'):
        write_point_cloud(tmp_path / 'bad.ply', xyz.astype(complex))


def test_an_integer_npy_in_utm_is_read_exactly_and_a_complex_transform_is_refused(tmp_path):
    # millimetres in UTM: beyond 2^24, where float32 no longer holds every integer
    xyz = np.array([[500_123_457, 4_500_789_013, 105_001], [500_124_459, 4_500_790_011, 106_003]]
                   * 5, dtype=np.int64)
    np.save(tmp_path / 'map.npy', xyz)
    back = read_point_cloud(tmp_path / 'map.npy')
    assert back.dtype == np.float64
    np.testing.assert_array_equal(back, xyz)
    np.save(tmp_path / 'T.npy', np.eye(4) + 0j)
    with pytest.raises(InputError, match='real numbers'):
        read_transform(tmp_path / 'T.npy')
    from cross_pcr_ros.data.io import check_rigid

    with pytest.raises(InputError, match='real numbers'):   # numpy reads it as integers
        check_rigid([[True, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]])


def test_text_outputs_follow_links_and_write_to_pipes(tmp_path):
    """A JSON or YAML output behind a symbolic link replaces the file it names (the link stays);
    one that is a pipe (or /dev/stdout) is written to directly, not replaced by a file."""
    import os
    import threading

    from cross_pcr_ros.data.io import write_text_whole

    (tmp_path / 'real').mkdir()
    (tmp_path / 'real' / 'res.json').write_text('old')
    (tmp_path / 'link.json').symlink_to(tmp_path / 'real' / 'res.json')
    write_text_whole(tmp_path / 'link.json', 'new')
    assert (tmp_path / 'link.json').is_symlink()
    assert (tmp_path / 'real' / 'res.json').read_text() == 'new'
    assert sorted(p.name for p in (tmp_path / 'real').iterdir()) == ['res.json']
    fifo = tmp_path / 'out.json'
    os.mkfifo(fifo)
    got = []
    reader = threading.Thread(target=lambda: got.append(fifo.read_text()))
    reader.start()
    write_text_whole(fifo, '{"a": 1}')
    reader.join(10)
    assert got == ['{"a": 1}'] and fifo.is_fifo()


@pytest.mark.parametrize('mode', ['a', 'w'])
def test_a_text_output_to_dev_stdout_redirected_to_a_file_appends_to_it(tmp_path, mode):
    """`-o /dev/stdout > log` (or `>> log`): /dev/stdout names the log file; replacing it would
    cut off the rest of the output and, with `>>`, drop what the log held."""
    import subprocess
    import sys

    log = tmp_path / 'log.txt'
    log.write_text('before\n')
    expected = ('before\n' if mode == 'a' else '') + 'first\njson\nlast\n'
    code = ('import sys; print("first", flush=True); '
            'from cross_pcr_ros.data.io import write_text_whole; '
            'write_text_whole("/dev/stdout", "json\\n"); print("last", flush=True)')
    with open(log, mode) as out:
        subprocess.run([sys.executable, '-c', code], stdout=out, check=True,
                       cwd=Path(__file__).resolve().parents[1])
    assert log.read_text() == expected


def test_a_damaged_or_renamed_npy_is_an_input_error(tmp_path):
    good = tmp_path / 'ok.npy'
    np.save(good, np.zeros((50, 3), np.float32))
    raw = bytearray(good.read_bytes())
    raw[raw.index(b'}')] = 32   # the header's dict left open
    (tmp_path / 'bad.npy').write_bytes(bytes(raw))
    np.savez(tmp_path / 'pts.npz', a=np.zeros((5, 3)))
    (tmp_path / 'pts.npy').write_bytes((tmp_path / 'pts.npz').read_bytes())
    for name in ('bad.npy', 'pts.npy'):
        with pytest.raises(InputError, match='not a'):
            read_point_cloud(tmp_path / name)
        with pytest.raises(InputError, match='not a'):
            read_transform(tmp_path / name)


def test_a_comma_with_a_blank_on_one_side_separates(tmp_path):
    """``1 ,2 ,3`` and left-aligned columns are commas that separate, not decimal commas (a
    decimal comma has digits on both sides): the points numpy's own comma reader gives."""
    cases = {'blank_before.csv': b'1 ,2 ,3\n4 ,5 ,6\n',
             'aligned.csv': b'10    ,20    ,30\n40    ,50    ,60\n'}
    for name, text in cases.items():
        path = tmp_path / name
        path.write_bytes(text)
        np.testing.assert_array_equal(read_point_cloud(path),
                                      np.loadtxt(path, delimiter=',').astype(np.float32))
    decimal = tmp_path / 'decimal.txt'
    decimal.write_bytes(b'1,5\t2,5\t3,5\n')        # still read as decimal commas
    np.testing.assert_allclose(read_point_cloud(decimal), [[1.5, 2.5, 3.5]])


def test_npy_files_that_are_not_point_tables_say_why(tmp_path):
    transposed = tmp_path / 'transposed.npy'
    np.save(transposed, np.random.default_rng(0).random((3, 500)))
    _raises(transposed, r'looks transposed .*points\.T')
    structured = tmp_path / 'structured.npy'
    np.save(structured, np.zeros(5, dtype=[('x', 'f4'), ('y', 'f4'), ('z', 'f4')]))
    _raises(structured, 'a structured array')
    text = tmp_path / 'text.npy'
    text.write_bytes(b'1 2 3\n')
    with pytest.raises(InputError, match='not a .npy file') as info:
        read_point_cloud(text)
    assert 'pickle' not in str(info.value)
    # A header that promises more than the file holds: refused before numpy allocates it.
    huge = tmp_path / 'huge.npy'
    with open(huge, 'wb') as f:
        np.lib.format.write_array_header_1_0(
            f, {'descr': '<f4', 'fortran_order': False, 'shape': (100_000_000_000, 3)})
        f.write(bytes(120))
    _raises(huge, r'header says shape \(100000000000, 3\).* 120 bytes follow it')


def test_a_pcd_count_beyond_any_field_is_a_damaged_header(tmp_path):
    path = tmp_path / 'count.pcd'
    path.write_bytes(b'VERSION .7\nFIELDS x y z d\nSIZE 4 4 4 4\nTYPE F F F F\n'
                     b'COUNT 1 1 1 3000000000\nWIDTH 1\nHEIGHT 1\nPOINTS 1\nDATA binary\n'
                     + bytes(16))
    _raises(path, "field 'd' has COUNT 3000000000 .*a damaged header")


def test_a_bad_value_in_the_first_row_is_reported_not_taken_for_a_header(tmp_path):
    path = tmp_path / 'bad.xyz'
    path.write_bytes(b'1 2 3x\n4 5 6\n7 8 9\n')
    _raises(path, "line 1 has the non-numeric value '3x'")
    header = tmp_path / 'header.xyz'
    header.write_bytes(b'x y z\n4 5 6\n7 8 9\n')
    np.testing.assert_array_equal(read_point_cloud(header), [[4, 5, 6], [7, 8, 9]])
    later = tmp_path / 'later.xyz'
    later.write_bytes(b'x y z\n4 5 6\n7 8 nine\n')
    _raises(later, "line 3 has the non-numeric value 'nine'")


def test_a_scaled_matrix_is_not_blamed_on_rounding(tmp_path):
    scaled = tmp_path / 'scaled.txt'
    np.savetxt(scaled, np.diag([2.0, 2.0, 2.0, 1.0]))
    with pytest.raises(InputError, match='scales or shears') as info:
        read_transform(scaled)
    assert 'decimals' not in str(info.value)
    rounded = tmp_path / 'rounded.txt'
    R = np.array([[0.36, -0.48, 0.8], [0.8, 0.6, 0.0], [-0.48, 0.64, 0.6]]) + 0.002
    np.savetxt(rounded, np.block([[R, np.zeros((3, 1))], [np.zeros((1, 3)), np.ones((1, 1))]]))
    with pytest.raises(InputError, match='rounded to 3 decimals'):
        read_transform(rounded)


@pytest.mark.parametrize('fmt', ['ply', 'pcd'])
def test_a_single_float32_coordinate_field_keeps_the_cloud_in_float32(tmp_path, fmt):
    """A ``double x`` beside ``float y`` and ``float z`` at UTM reach: y and z hold only
    float32's rounding (0.25-0.5 m there). Read as float64 they would pass for exact and slip
    past the registrar's refusal of coarse floats; the narrowest field decides."""
    xyz = np.random.default_rng(4).uniform(-5, 5, (50, 3)) + [5e5, 5e6, 300.0]
    path = tmp_path / f'mixed.{fmt}'
    y, z = xyz[:, 1].astype(np.float32), xyz[:, 2].astype(np.float32)
    if fmt == 'ply':
        header = ('ply\nformat binary_little_endian 1.0\nelement vertex 50\n'
                  'property double x\nproperty float y\nproperty float z\nend_header\n')
    else:
        header = ('# .PCD v0.7\nVERSION 0.7\nFIELDS x y z\nSIZE 8 4 4\nTYPE F F F\n'
                  'COUNT 1 1 1\nWIDTH 50\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\nPOINTS 50\n'
                  'DATA binary\n')
    record = np.dtype([('x', '<f8'), ('y', '<f4'), ('z', '<f4')])
    rows = np.empty(50, record)
    rows['x'], rows['y'], rows['z'] = xyz[:, 0], y, z
    path.write_bytes(header.encode() + rows.tobytes())
    cloud = read_point_cloud_fields(path)
    assert cloud.xyz.dtype == np.float32
    assert cloud.fields['x'].dtype == np.float64    # the field itself as stored
    from cross_pcr_ros.core import Registrar
    with pytest.raises(InputError, match='float32 coordinates'):
        Registrar().prepare(read_point_cloud(path))
    # All three in double: float64, exact.
    exact = tmp_path / f'exact.{fmt}'
    write_point_cloud(exact, xyz)
    assert read_point_cloud(exact).dtype == np.float64


def test_a_float16_field_is_judged_by_its_own_reach():
    """Coarse float16 is refused by the field that holds it: a fine ``half x`` beside float32
    y and z at 5 km is taken; a coarse ``half x`` beside a far float32 y is refused."""
    from cross_pcr_ros.data.fields import stored_coordinates

    rng = np.random.default_rng(2)
    fine = rng.uniform(-5, 5, 10).astype(np.float16)
    far = rng.uniform(4000, 5000, 10).astype(np.float32)
    assert stored_coordinates([fine, far, far]).dtype == np.float32
    coarse = rng.uniform(2500, 3000, 10).astype(np.float16)
    with pytest.raises(InputError, match='float16 coordinates up to'):
        stored_coordinates([coarse, np.full(10, 7e4, np.float32), far])
