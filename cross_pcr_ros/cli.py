"""``cross-pcr``: command-line registration, evaluation and configuration.

Subcommands::

    cross-pcr register SOURCE TARGET [--config FILE] [--set KEY=VALUE ...] [--init FILE]
                       [--gravity X,Y,Z [--height H]] [--output result.json]
                       [--correspondences corr.ply]
    cross-pcr calibrate SOURCE [SOURCE ...] --target TARGET [--target TARGET ...]
                        [--init FILE [--radius-m R] [--radius-deg A]] [--parent-frame F]
                        [--child-frame F] [--min-samples N] [--no-joint] [--output FILE]
                        [--results results.json] [--config FILE] [--set KEY=VALUE ...]
    cross-pcr evaluate MANIFEST.json [--config FILE] [--set KEY=VALUE ...] [--output results.json]
                       [--target-voxel V] [--baseline NAME ...] [--criterion cross_source|rmse]
                       [--gravity [--height]]
    cross-pcr evaluate --synthetic lidar|sfm [--synthetic-seeds A:B] [--gravity [--height]] ...
    cross-pcr evaluate --ablation [MANIFEST.json] [--ablation-checkpoint NAME=PATH ...]
                       [--ablation-rows ...] [--ablation-data ...] [--ablation-seeds A:B]
    cross-pcr config [--config FILE] [--set KEY=VALUE ...] [--format yaml|json]
    cross-pcr bench [--output-dir docs] [--quick] [--datasets ...] [--methods ...] [--replot]
    cross-pcr scaling [--output-dir docs] [--source-sizes ...] [--map-sizes ...] [--backends ...]
                      [--rivals ...]
    cross-pcr calibration-bench [--output-dir docs] [--seeds A:B] [--places N] [--modes ...]
    cross-pcr node-bench [--output-dir docs] [--duration 60] [--rate 30] [--map-points N]
    cross-pcr synth --out DIR --seeds A:B [--kind KIND] [--rotation so3|yaw|none]
    cross-pcr train --data DIR [--val-data DIR] [--out runs/NAME] [--resume] ...

``--set`` values are parsed as YAML scalars (``--set sparse.top_k=1 --set
refinement.method=none``), except that only ``true`` and ``false`` are booleans: ``off``,
``no``, ``on`` and ``yes`` stay the words they are (``--set sparse.second_order=off``). The
manifest format of ``evaluate`` is documented in :mod:`cross_pcr_ros.evaluation.evaluate`.

Exit status: 0 when the command ran (a rejected registration included), 1 when ``calibrate``
writes no extrinsic (fewer accepted registrations than ``--min-samples`` without ``--init``,
or with ``--no-joint``, or a joint fit that moved too far from its start), 2 on bad input
(missing file, unknown config key, malformed matrix or manifest) with a one-line message on
stderr, 130 on interrupt.
Heavy modules (the registrar, Open3D, torch) load inside the subcommands, so ``cross-pcr --help``
stays fast.
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import logging
import math
import os
from pathlib import Path
import re
import sys
import tempfile
import textwrap
from typing import Any, Sequence

from . import __version__
from .progress import ProgressBar

PROG = 'cross-pcr'
#: Names of the Open3D baselines (``cross_pcr_ros.evaluation.baselines.BASELINES``); listed here
#: so that building the parser imports nothing heavy.
BASELINE_NAMES = ('fpfh_ransac', 'fpfh_ransac_icp', 'fgr')
#: Colours (RGB in [0, 1]) of the correspondence cloud written by ``register``.
INLIER_COLOR = (0.0, 0.8, 0.0)
OUTLIER_COLOR = (0.9, 0.0, 0.0)

# Named explicitly: under `python -m` __name__ is '__main__', outside the package's logger.
_log = logging.getLogger('cross_pcr_ros.cli')


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``cross-pcr`` command line.

    :param argv: arguments without the program name (``None``: ``sys.argv[1:]``).
    :returns: the exit status (0 ran, 2 bad input, 130 interrupted).
    """
    argv = _glue_negative_vectors(list(sys.argv[1:] if argv is None else argv))
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits on --help and on usage errors
        return exc.code if isinstance(exc.code, int) else 2
    if args.command is None:
        parser.print_help(sys.stderr)
        return 2
    args.argv = argv
    from .core.errors import CrossPCRError

    package_logger = logging.getLogger('cross_pcr_ros')
    old_level = package_logger.level
    handler = _configure_logging(args.verbose)
    try:
        return args.run(args)
    except CrossPCRError as exc:
        return _fail(str(exc))
    except OSError as exc:
        where = f'{exc.filename}: ' if exc.filename else ''
        return _fail(f'{where}{exc.strerror or exc}')
    except KeyboardInterrupt:
        print(f'{PROG}: interrupted', file=sys.stderr)
        return 130
    finally:
        package_logger.removeHandler(handler)
        package_logger.setLevel(old_level)


def build_parser() -> argparse.ArgumentParser:
    """The argument parser of ``cross-pcr`` (one subparser per subcommand)."""
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument('-v', '--verbose', action='count', default=argparse.SUPPRESS,
                        help='log more (-v info, -vv debug)')
    configured = argparse.ArgumentParser(add_help=False)
    configured.add_argument('--config', metavar='FILE', type=Path,
                            help='registrar config: YAML file or ROS 2 parameter file')
    configured.add_argument('--set', metavar='KEY=VALUE', dest='overrides', action='append',
                            type=_parse_override, default=[],
                            help='override one config leaf, value parsed as YAML but for '
                                 'booleans, which are only true and false (off, no, on, yes '
                                 'stay words), e.g. --set sparse.top_k=1 (repeatable; see '
                                 '`cross-pcr config`)')

    parser = argparse.ArgumentParser(
        prog=PROG, description='Cross-source point cloud registration (Cross-PCR).')
    parser.add_argument('--version', action='version', version=f'%(prog)s {__version__}')
    parser.add_argument('-v', '--verbose', action='count', default=0,
                        help='log more (-v info, -vv debug)')
    sub = parser.add_subparsers(dest='command', metavar='COMMAND')

    reg = sub.add_parser(
        'register', parents=[common, configured], help='register SOURCE onto TARGET',
        description='Register SOURCE onto TARGET and print a one-line summary. Clouds: .ply, '
                    '.pcd, .npy, .xyz, .txt, .csv.')
    reg.add_argument('source', type=Path, help='source cloud (mapped into the target frame)')
    reg.add_argument('target', type=Path, help='target cloud')
    reg.add_argument('--init', metavar='FILE', type=Path,
                     help='initial guess T_target_source: 4x4 matrix file (.txt, .npy, or .json / '
                          '.yaml holding it, also under T_target_source or matrix)')
    reg.add_argument('--crop-radius', metavar='M', type=_positive_float,
                     help='register against the target points within M m of where --init '
                          "puts the source's median point (as the node crops): a large map "
                          'keeps its detail near the guess instead of being thinned whole to '
                          "pyramid.max_dense_points (the frame's extent about its middle plus "
                          "the guess's uncertainty, e.g. 8)")
    reg.add_argument('--gravity', metavar='X,Y,Z', type=_vector3,
                     help='direction of gravity (down) in the source frame, e.g. from an IMU; '
                          "the target's down is gravity.target_down (default -z)")
    reg.add_argument('--height', metavar='H', type=_finite_float,
                     help="height of the source origin along the target's up [m], e.g. a "
                          "camera's mount height on a ground robot whose map has the floor at "
                          '0 (needs --gravity; see gravity.height_tolerance)')
    reg.add_argument('--output', '-o', metavar='JSON', type=Path,
                     help='write the result (T_target_source, fitness, inlier_rmse, counts, '
                          'verdict, timings_ms) as JSON')
    reg.add_argument('--correspondences', metavar='PLY', type=Path,
                     help='write both ends of each final correspondence in the target frame, '
                          'inliers green, outliers red')
    reg.set_defaults(run=_cmd_register)

    cal = sub.add_parser(
        'calibrate', parents=[common, configured],
        help='extrinsic of a camera on a LiDAR from recordings at several places',
        description='Register each camera frame (SOURCE, camera frame) against the LiDAR scan '
                    'taken with it (TARGET, LiDAR frame), keep the accepted answers that agree '
                    'and average them, then fit that one T_lidar_camera (p_lidar = T '
                    'p_camera) to all recordings at once (point-to-plane, every place '
                    'constraining the directions it sees). Print it with its spread and '
                    'sigma; write it as YAML (quaternion, rpy, matrix, URDF joint, '
                    'static_transform_publisher line).')
    cal.add_argument('sources', nargs='+', type=Path, metavar='SOURCE',
                     help='camera clouds, one per recording')
    cal.add_argument('--target', '-t', dest='targets', action='append', type=Path,
                     required=True, metavar='TARGET',
                     help='LiDAR scan of each recording, in the order of the sources; give one '
                          'to register every source against it (a static rig: its recordings '
                          'are then no independent samples, and their spreads understate the '
                          'uncertainty)')
    cal.add_argument('--init', metavar='FILE', type=Path,
                     help='the extrinsic as designed (CAD), a 4x4 matrix file (as for register '
                          '--init): '
                          'every registration starts from it and stays within --radius-m and '
                          '--radius-deg of it (prior.mode=restrict); without it each recording '
                          'is registered globally')
    cal.add_argument('--radius-m', type=_positive_float, default=None, metavar='R',
                     help='how far the translation may be from --init [m] (default 0.25)')
    cal.add_argument('--radius-deg', type=_positive_float, default=None, metavar='A',
                     help='how far the rotation may be from --init [deg] (default 10)')
    cal.add_argument('--parent-frame', default='lidar',
                     help='frame name of the targets, for the output (default lidar)')
    cal.add_argument('--child-frame', default='camera',
                     help='frame name of the sources, for the output (default camera)')
    cal.add_argument('--min-samples', type=int, default=3, metavar='N',
                     help='fewest accepted registrations to average (default 3); with fewer the '
                          'joint fit starts from --init, and without --init (or with '
                          '--no-joint) the command exits with 1 and writes no extrinsic')
    cal.add_argument('--no-joint', dest='joint', action='store_false',
                     help='report the average of the accepted registrations without fitting it '
                          'to all recordings at once (the joint fit is on by default)')
    cal.add_argument('--output', '-o', metavar='YAML', type=Path,
                     help='write the extrinsic as YAML')
    cal.add_argument('--results', metavar='JSON', type=Path,
                     help='write every registration (T_target_source, verdict, fitness, whether '
                          'the average kept it) and the extrinsic as JSON')
    cal.set_defaults(run=_cmd_calibrate)

    ev = sub.add_parser(
        'evaluate', parents=[common, configured], help='benchmark a manifest of pairs',
        description='Register every pair of a manifest (JSON list of {"name", "source", '
                    '"target", "gt"}; relative paths against the manifest folder), or of '
                    'simulated rooms (--synthetic), and report RR, IR, FMR, RE, TE and time.')
    ev.add_argument('manifest', type=Path, nargs='?',
                    help='manifest JSON file (with --ablation optional: default the 3DMatch '
                         'pairs of ../shared/data/manifest.json; not with --synthetic)')
    ev.add_argument('--synthetic', choices=('lidar', 'sfm'),
                    help='instead of a manifest, the first well-posed view of each synthetic '
                         'room: depth camera vs 16-beam LiDAR map (lidar) or vs SfM-like '
                         'cloud (sfm)')
    ev.add_argument('--synthetic-seeds', metavar='A:B',
                    help='room seeds of --synthetic: A:B (A to B-1), a,b,c or n (default '
                         "1020:1040, the benchmark's test seeds)")
    ev.add_argument('--gravity', action='store_true',
                    help='also give the registrar the direction of gravity in the source '
                         'frame: the ground truth turned by 1 deg, as from an IMU (the '
                         "benchmark's cross_pcr_gravity; the target's down is "
                         'gravity.target_down)')
    ev.add_argument('--height', action='store_true',
                    help="with --gravity, also the source origin's height along the target's "
                         "up from the ground truth, 2 cm off (the benchmark's "
                         'cross_pcr_planar: a camera on a ground robot)')
    ev.add_argument('--output', '-o', metavar='JSON', type=Path,
                    help='write per-pair records and the summary as JSON')
    ev.add_argument('--target-voxel', metavar='V', type=_positive_float,
                    help='3DMatch-DD protocol: voxel-downsample only the target [m]')
    ev.add_argument('--baseline', metavar='NAME', dest='baselines', action='append',
                    choices=BASELINE_NAMES, default=[],
                    help='also run an Open3D baseline (repeatable): ' + ', '.join(BASELINE_NAMES))
    ev.add_argument('--baseline-voxel', metavar='V', type=_positive_float,
                    help='voxel size of the baselines [m] (default: pyramid.voxel_size, or '
                         '--target-voxel where that is larger, as the bench runs 3DMatch-DD)')
    ev.add_argument('--criterion', choices=('cross_source', 'rmse'), default='cross_source',
                    help='success: cross_source (RE < 15 deg and TE < 0.3 m, default) or rmse '
                         '(RMSE < 0.2 m)')
    ev.add_argument('--ablation', action='store_true',
                    help="run the paper's ablation rows (Table 6: encoder, loose generation, "
                         'strict selection, one vs two stages) as overrides of the config and '
                         'print one table per data (see docs/ablation.md)')
    ev.add_argument('--ablation-checkpoint', metavar='NAME=PATH', dest='ablation_checkpoints',
                    action='append',
                    help='learned checkpoint of an encoder row: dre=PATH or fpn=PATH '
                         '(repeatable; rows without one are printed as skipped)')
    ev.add_argument('--ablation-rows', metavar='LIST',
                    help='comma-separated row groups (default: encoder,loose,strict,stage)')
    ev.add_argument('--ablation-data', metavar='LIST',
                    help='comma-separated data: manifest, synthetic_lidar, synthetic_sfm '
                         '(default: manifest)')
    ev.add_argument('--ablation-seeds', metavar='A:B',
                    help='seeds of the synthetic data: A:B (A to B-1), a,b,c or n (default '
                         '1000:1005, test seeds)')
    ev.set_defaults(run=_cmd_evaluate)

    cfg = sub.add_parser(
        'config', parents=[common, configured], help='print the configuration',
        description='Print the registrar configuration (defaults, or a file with overrides) '
                    'with the meaning, unit and range of each leaf.')
    cfg.add_argument('--format', choices=('yaml', 'json'), default='yaml',
                     help='yaml (commented, loadable with --config) or json')
    cfg.set_defaults(run=_cmd_config)

    bench = sub.add_parser(
        'bench', parents=[common, configured], help='run the benchmark suite',
        description='Run the registrar (alone, and given gravity as from an IMU), global '
                    'baselines (Open3D FPFH + RANSAC with and without ICP, FGR) and local '
                    'refiners from a perturbed guess (the registrar '
                    'with the guess, Open3D ICP and GICP, small_gicp, probreg FilterReg) on the '
                    'real pairs of the data manifest, the same pairs randomly rotated, the '
                    '3DMatch-DD protocol and the synthetic cross-source pairs (depth camera vs '
                    '16-beam LiDAR map, vs SfM-like cloud); write benchmarks.md and '
                    'benchmarks.json. Each dataset applies its own config overrides on top of '
                    '--config / --set (listed in the report). A method whose package is missing '
                    'is reported as not installed, with the pip command that installs it.')
    bench.add_argument('--quick', action='store_true',
                       help='smoke test in a few minutes: synthetic seeds 1000:1002 (SfM-like '
                            'pairs 1000 only), 3DMatch-DD target voxel 0.1, 1 rotation per '
                            'real pair')
    bench.add_argument('--replot', action='store_true',
                       help='run nothing: draw benchmarks.png again from the benchmarks.json '
                            'in --output-dir (needs matplotlib)')
    bench.add_argument('--output-dir', metavar='DIR', type=Path,
                       help='folder of benchmarks.md and benchmarks.json (default: docs; with '
                            '--quick build/bench-quick, so that a smoke test never replaces '
                            'the reference results)')
    bench.add_argument('--data', metavar='DIR', type=Path,
                       help='folder of manifest.json (default: ../shared/data next to the '
                            'working directory or the repository)')
    bench.add_argument('--synthetic-seeds', metavar='A:B',
                       help='synthetic seeds: A:B (A to B-1), a,b,c or n (default 1020:1040, '
                            'test seeds, which some decisions have followed since: clean '
                            'held-out figures need 1040 and up; 1040-1079 were measured once, '
                            'docs/heldout, and 1080 and up never)')
    bench.add_argument('--methods', metavar='LIST',
                       help='comma-separated methods (cross_pcr always runs; default: all, '
                            'as listed in the Methods table of docs/benchmarks.md)')
    bench.add_argument('--datasets', metavar='LIST',
                       help='comma-separated datasets (default: real,real_rotated,3dmatch_dd,'
                            'synthetic_lidar,synthetic_sfm)')
    bench.add_argument('--pairs', metavar='LIST',
                       help='only these manifest pairs, by name (real, real_rotated and '
                            '3dmatch_dd)')
    bench.add_argument('--target-voxels', metavar='LIST',
                       help='3DMatch-DD target voxels [m] (default 0.05,0.1)')
    bench.add_argument('--rotations', metavar='N', type=int,
                       help='random rotations of each real pair in real_rotated (default 3, '
                            '--quick 1)')
    bench.add_argument('--perturbation', metavar='DEG,M',
                       help='guess of the local methods: the ground truth rotated by DEG about '
                            'a random axis and shifted by M metres (default 10,0.5)')
    bench.set_defaults(run=_cmd_bench)

    scale = sub.add_parser(
        'scaling', parents=[common, configured],
        help='latency and memory against source and map size',
        description='Register a synthetic 640x480 frame subsampled to growing sizes against a '
                    'prepared map, and a full frame against growing maps (cropped around the '
                    'guess, and whole); write scaling.md, scaling.json and scaling.png.')
    scale.add_argument('--output-dir', type=Path, default=Path('docs'),
                       help='folder for the report (default docs)')
    scale.add_argument('--source-sizes', metavar='N,N,...', default=None,
                       help='source sizes (default 5000,...,300000)')
    scale.add_argument('--map-sizes', metavar='N,N,...', default=None,
                       help='map sizes (default 100000,...,10000000)')
    scale.add_argument('--repeats', type=int, default=3, help='runs per size (median)')
    scale.add_argument('--crop-radius', type=_positive_float, default=None, metavar='M',
                       help="crop radius [m] about where the guess puts the frame's median "
                            'point (default 6)')
    scale.add_argument('--backends', metavar='NAME,...', default='learned',
                       help='other feature backends also timed on the largest source, each with '
                            'the map prepared by it (default learned; "" for none)')
    scale.add_argument('--rivals', metavar='NAME,...',
                       default='decoded,track,global,fpfh_ransac,fpfh_ransac_equal',
                       help='alternatives also timed on the largest source: decoded (this '
                            'registrar from the guess, decoding the frame from a 640 x 480 '
                            'PointCloud2 inside the timing), track (this '
                            'registrar from the guess with prior.mode track), global (this '
                            'registrar without the guess), fpfh_ransac (Open3D FPFH + RANSAC '
                            "at the benchmark's camera-vs-LiDAR voxel, the map's features "
                            "computed once), fpfh_ransac_equal (the same at this registrar's "
                            'voxel); default all five, "" for none')
    scale.set_defaults(run=_cmd_scaling)

    calbench = sub.add_parser(
        'calibration-bench', parents=[common, configured],
        help='how well calibrate recovers simulated camera-LiDAR rigs (docs/calibration.md)',
        description='Simulate camera-LiDAR rigs on the test seeds, register every recording '
                    'from a CAD guess and without one, average as `calibrate` does and report '
                    'the errors against the truth (docs/calibration.md, .json).')
    _add_report_arguments(calbench, 'calibration', 'rig seeds', '1000:1010', 'test seeds')
    calbench.add_argument('--places', type=int, default=12, metavar='N',
                          help='recordings per rig (default 12)')
    calbench.add_argument('--modes', nargs='+', choices=('cad', 'global'),
                          default=['cad', 'global'], help='cad (from a guess), global, or both')
    calbench.set_defaults(run=_cmd_calibration_bench)

    motion = sub.add_parser(
        'motion-bench', parents=[common, configured],
        help="the node's priors (ros.motion_model) on a simulated camera sweep "
             '(docs/motion.md)',
        description='Simulate a panning and swaying depth camera in tuning rooms, track it at '
                    'the rate a node registers at from the last accepted pose and from a '
                    'constant-velocity prediction, and report frames right, accepted and time '
                    '(docs/motion.md, .json).')
    _add_report_arguments(motion, 'motion', 'room seeds', '1:11', 'tuning seeds')
    motion.add_argument('--frames', type=int, default=13, metavar='N',
                        help='frames per sweep (default 13)')
    motion.add_argument('--rate', type=float, default=3.0, metavar='HZ',
                        help='registrations per second (default 3)')
    motion.set_defaults(run=_cmd_motion_bench)

    node_bench = sub.add_parser(
        'node-bench', parents=[common],
        help='throughput of the running registrar node (camera clouds at 30 Hz, 1M-point map)',
        description='Start the registrar node in a child process, publish a 1M-point map and '
                    '640x480 depth clouds at 30 Hz to it for 60 s, and report frames received, '
                    'registered and dropped, latency, memory and CPU '
                    '(docs/node_throughput.md).')
    add_node_bench_arguments(node_bench)
    node_bench.set_defaults(run=_cmd_node_bench)

    synth = sub.add_parser(
        'synth', parents=[common], help='write training samples (.npz)',
        description='Write training samples (voxel pyramids, ground truth T_target_source, '
                    'metadata) as .npz files, one per pair: synthetic pairs by seed, or the '
                    'pairs of a real dataset (--from DIR, 3DMatch or 3DCSR layout). Seed '
                    'splits: train 10000:20000, val 20000:21000; 1000-1099 are the benchmark '
                    'test seeds. Existing files are kept, so a stopped run resumes.')
    synth.add_argument('--out', metavar='DIR', type=Path, required=True, help='output folder')
    synth.add_argument('--seeds', metavar='A:B',
                       help='synthetic seeds: A:B (A to B-1), a,b,c, or train / val / test')
    synth.add_argument('--kind', default=None,
                       choices=('mixed', 'lidar', 'sfm', 'cross', 'same', 'camera_lidar',
                                'camera_sfm', 'camera_camera', 'lidar_lidar'),
                       help='pair kinds: lidar (camera vs LiDAR map), sfm (camera vs SfM-like '
                            'cloud), same (camera vs camera, LiDAR vs LiDAR), mixed (all, '
                            'default; --set kind= the same)')
    synth.add_argument('--rotation', choices=('so3', 'yaw', 'none'),
                       help='random source rotation: so3 (default), yaw (about gravity), none')
    synth.add_argument('--from', dest='real', metavar='DIR', type=Path,
                       help='convert the pairs of a 3DMatch or 3DCSR folder instead')
    synth.add_argument('--seed', type=int, default=None,
                       help='augmentation seed of --from pairs (default 0)')
    synth.add_argument('--no-augment', action='store_true',
                       help='no density, noise or rotation augmentation')
    synth.add_argument('--set', metavar='KEY=VALUE', dest='data_overrides', action='append',
                       type=_parse_override, default=[],
                       help='override a data setting, e.g. --set camera_width=320 (repeatable; '
                            'see docs/training.md)')
    synth.add_argument('--overwrite', action='store_true', help='rewrite existing samples')
    synth.set_defaults(run=_cmd_synth)

    train = sub.add_parser(
        'train', parents=[common], help='train the Cross-PCR network',
        description='Train the learned features on a folder of samples (cross-pcr synth) or a '
                    '3DMatch / 3DCSR folder; validate with IR, FMR and RR; write a run folder '
                    '(config, command, versions, metrics.jsonl, validation curve, '
                    'checkpoints/last.pt and best.pt). Multi-GPU: torchrun --nproc_per_node N '
                    '-m cross_pcr_ros.cli train ...')
    train.add_argument('--data', metavar='DIR', type=Path, required=True,
                       help='training data folder')
    train.add_argument('--val-data', metavar='DIR', type=Path,
                       help='validation data folder (default: no validation)')
    train.add_argument('--out', metavar='DIR', type=Path, default=Path('runs/train'),
                       help='run folder (default: runs/train)')
    train.add_argument('--epochs', type=int, help='epochs (default 40)')
    train.add_argument('--lr', type=_positive_float, help='Adam learning rate (default 1e-4)')
    train.add_argument('--lr-decay', type=_positive_float,
                       help='learning-rate factor per epoch (default 0.95)')
    train.add_argument('--rotation', choices=('so3', 'yaw', 'none'),
                       help='extra source rotation drawn per epoch and sample: so3 (default), '
                            "yaw (about the sample's gravity axis) or none; also the rotation "
                            "of a real pair's own augmentation (unless --data-set rotation=)")
    train.add_argument('--max-rotation', type=_positive_float, metavar='DEG',
                       help='largest angle of that rotation [deg] (default 180)')
    train.add_argument('--device', default='auto',
                       help='auto (default), cpu, cuda, cuda:N')
    train.add_argument('--resume', action='store_true',
                       help='continue the run in --out from its last checkpoint')
    train.add_argument('--init', metavar='CHECKPOINT',
                       help='start a new run from the weights of this checkpoint where names '
                            'and shapes match (fine-tuning; ignored with --resume)')
    train.add_argument('--max-steps', type=int, help='stop after N steps in total')
    train.add_argument('--seed', type=int, help='seed of order and augmentation (default 0)')
    train.add_argument('--val-every', type=int,
                       help='validate every N steps (default: after each epoch)')
    train.add_argument('--val-pairs', type=int, help='validation pairs for IR / FMR (32)')
    train.add_argument('--rr-pairs', type=int,
                       help='validation pairs registered for RR (default 4, 0 = off)')
    train.add_argument('--workers', type=int, help='data loader workers (default 0)')
    train.add_argument('--threads', type=int,
                       help='torch CPU threads (default: torch decides; 1 is often fastest on '
                            'a busy CPU)')
    train.add_argument('--model', metavar='KEY=VALUE', dest='model_overrides',
                       action='append', type=_parse_override, default=[],
                       help='override a model setting, e.g. --model d_model=256 (repeatable)')
    train.add_argument('--loss', metavar='KEY=VALUE', dest='loss_overrides', action='append',
                       type=_parse_override, default=[], help='override a loss setting')
    train.add_argument('--data-set', metavar='KEY=VALUE', dest='data_overrides',
                       action='append', type=_parse_override, default=[],
                       help='override a data setting (real-data folders only)')
    train.set_defaults(run=_cmd_train)
    return parser


# -- subcommands ----------------------------------------------------------------------------------
def _cmd_register(args: argparse.Namespace) -> int:
    import numpy as np

    from .core import Registrar
    from .core.errors import InputError
    from .data.io import read_point_cloud, read_transform

    config = _load_config(args)
    # The outputs are checked before the registration runs, so that its result is not lost.
    _distinct_outputs([(args.output, '--output'), (args.correspondences, '--correspondences')],
                      [(args.source, 'the source'), (args.target, 'the target'),
                       (args.init, '--init'), (args.config, '--config')])
    if args.output is not None:
        _writable(args.output, '--output')
    if args.correspondences is not None:
        from .data.io import POINT_CLOUD_EXTENSIONS

        _writable(args.correspondences, '--correspondences', POINT_CLOUD_EXTENSIONS)
    source = read_point_cloud(_existing(args.source, 'source'))
    target = read_point_cloud(_existing(args.target, 'target'))
    init = None
    if args.init is not None:
        try:
            init = read_transform(args.init)
        except InputError as exc:
            raise InputError(f'--init: {exc}') from exc
    if args.height is not None and args.gravity is None:
        raise InputError('--height needs --gravity')
    if args.crop_radius is not None:
        from .core import crop_centre, MapIndex

        if init is None:
            raise InputError('--crop-radius needs --init (the crop is centred where it puts '
                             "the source's median point)")
        # As the node centres its crop: over the points the range gate keeps.
        centre = crop_centre(init, source, min_range=config.pyramid.min_range,
                             max_range=config.pyramid.max_range)
        crop = MapIndex(target).crop(centre, args.crop_radius)
        if len(crop) < 3:
            raise InputError(f'--crop-radius: {len(crop)} target points within '
                             f'{args.crop_radius:g} m of {np.round(centre, 3).tolist()}, where '
                             "--init puts the source's median point; is the guess in the "
                             'target?')
        _log.info("target cropped to %d of %d points within %g m of where the guess puts the "
                  "source's median point", len(crop), len(target), args.crop_radius)
        target = crop
    result = Registrar(config).register(source, target, init_T_target_source=init,
                                        gravity_source=args.gravity, source_height=args.height)
    _print_out(repr(result))
    if args.output is not None:
        _write_json(args.output, result.to_dict())
        _log.info('wrote %s', args.output)
    if args.correspondences is not None:
        from .data.io import write_point_cloud

        T = np.asarray(result.T_target_source, dtype=np.float64)
        src = np.asarray(result.correspondences_source, dtype=np.float64)
        ends = np.concatenate([src @ T[:3, :3].T + T[:3, 3],
                               np.asarray(result.correspondences_target, dtype=np.float64)])
        inlier = np.tile(np.asarray(result.inlier_mask, dtype=bool), 2)
        colors = np.where(inlier[:, None], INLIER_COLOR, OUTLIER_COLOR)
        _parent(args.correspondences)
        # float64 ends beyond 1e4 m (a map in UTM) are written in float64, others in float32
        write_point_cloud(args.correspondences, ends, colors=colors.astype(np.float32))
        _log.info('wrote %s (%d correspondences)', args.correspondences, len(src))
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    import numpy as np

    from .core import Registrar
    from .core.errors import CrossPCRError, InputError
    from .core.extrinsics import calibration_config, Calibrator, extrinsic_dict, extrinsic_yaml
    from .core.geometry import relative_motion
    from .data.io import read_point_cloud, read_transform

    targets = list(args.targets)
    if len(targets) not in (1, len(args.sources)):
        raise InputError(f'give one --target or one per source: {len(args.sources)} sources, '
                         f'{len(targets)} targets')
    if args.min_samples < 1:
        raise InputError(f'--min-samples must be at least 1, got {args.min_samples}')
    # As tf2 names frames: no leading '/', and no blank or quote inside (the outputs put the
    # names into a URDF and a shell command line).
    parent, child = (name.strip().lstrip('/') for name in (args.parent_frame, args.child_frame))
    if not parent or not child or parent == child:
        raise InputError(f'--parent-frame and --child-frame must be two different non-empty '
                         f'frame names, got {args.parent_frame!r} and {args.child_frame!r} '
                         '(tf2 refuses a transform from a frame to itself)')
    for name, option in ((parent, '--parent-frame'), (child, '--child-frame')):
        if re.search(r'[\s\'"]', name):
            raise InputError(f'{option}: a frame name has no blank or quote, got {name!r}')
    for path in list(args.sources) + targets:
        _existing(path, 'cloud')
    if args.init is None and (args.radius_m is not None or args.radius_deg is not None):
        raise InputError('--radius-m and --radius-deg need --init (they bound the registrations '
                         'around it)')
    config = _load_config(args)
    _distinct_outputs([(args.output, '--output'), (args.results, '--results')],
                      [(path, 'a recording') for path in list(args.sources) + targets]
                      + [(args.init, '--init'), (args.config, '--config')])
    # The extrinsic is YAML (which --init reads back by its extension), the results JSON.
    for path, what, kinds in ((args.output, '--output', ('.yaml', '.yml')),
                              (args.results, '--results', None)):
        if path is not None:
            _writable(path, what, kinds)   # before the registrations, not after them
    init = None
    trust: dict[str, float] = {}
    if args.init is not None:
        _existing(args.init, '--init')
        try:
            init = read_transform(args.init)
        except InputError as exc:
            raise InputError(f'--init: {exc}') from exc
        radius_m, radius_deg = _calibration_radii(args)
        # Kept: prior.* given with --set, and those a --config file sets to other than the
        # defaults (as the node keeps them), unless --radius-m / --radius-deg name them.
        named = {'prior.translation_radius': args.radius_m,
                 'prior.rotation_radius': args.radius_deg}
        flags = {'prior.translation_radius': '--radius-m', 'prior.rotation_radius': '--radius-deg'}
        twice = [key for key, _ in args.overrides if named.get(key) is not None]
        if twice:
            raise InputError(f'--set {twice[0]} and {flags[twice[0]]} both set the same radius: '
                             'give one of them')
        keep = _kept_prior(args.overrides, args.config, config,
                           named=[k for k, v in named.items() if v is not None])
        config = calibration_config(config, radius_m=radius_m, radius_deg=radius_deg,
                                    keep=keep)
        # The joint fit may move its start as far as the registrations may move the guess
        # (the radii, or the prior.* values given with --set).
        trust = {'max_shift_m': config.prior.translation_radius,
                 'max_turn_deg': config.prior.rotation_radius}
    registrar = Registrar(config)
    calibrator = Calibrator(config.pyramid.voxel_size, min_samples=args.min_samples,
                            joint=args.joint, jackknife=True, **trust)
    if len(targets) == 1:
        targets = targets * len(args.sources)
    if len(args.sources) > 1 and len(set(targets)) == 1 or \
            len(set(zip(args.sources, targets))) < len(args.sources):
        # One scan for every frame (a static rig), or a pair given twice: the recordings are
        # not independent samples, and the spreads computed as if they were say too little.
        _log.warning('the recordings share one LiDAR scan (or repeat a pair): their errors are '
                     'not independent, so the standard errors and the jackknife understate the '
                     'uncertainty; record places of their own')
    # Every cloud is read first: an unreadable one stops the run before any registration.
    clouds = {path: read_point_cloud(path) for path in dict.fromkeys([*args.sources, *targets])}
    scans: dict[Path, Any] = {}
    records = []
    added: list[str] = []   # the recordings in the calibrator, by name
    for i, (source_path, target_path) in enumerate(zip(args.sources, targets)):
        # A recording whose cloud cannot be prepared (too few points, strays) is a failed
        # recording, named, and the run goes on with the others.
        try:
            if target_path not in scans:
                scans[target_path] = registrar.prepare(clouds[target_path],
                                                       name=str(target_path))
            # The frame prepared as register prepares a raw one (normals towards the sensor,
            # the range gate applied), once for the registration and the joint fit.
            pair = (registrar.prepare(clouds[source_path], viewpoint=np.zeros(3),
                                      apply_range_gate=True, name=str(source_path), up=None),
                    scans[target_path])
            result = registrar.register(*pair, init_T_target_source=init)
        except CrossPCRError as exc:
            records.append({'source': str(source_path), 'target': str(target_path),
                            'accepted': False, 'reason': f'error: {exc}', 'fitness': None,
                            'T_target_source': None})
            print(f'[{i + 1}/{len(args.sources)}] {source_path.name} -> {target_path.name}: '
                  f'not registered ({exc})')
            continue
        repeat = calibrator.same_place(*pair)
        if repeat is not None:
            # Kept (the files are the user's choice), but said: it counts a place twice.
            _log.warning('%s -> %s repeats the place of %s (the camera and the LiDAR see what '
                         'they saw there): not an independent sample, the standard errors and '
                         'the jackknife understate the uncertainty', source_path.name,
                         target_path.name, added[repeat])
        calibrator.add(*pair, result.T_target_source if result.accepted else None)
        added.append(f'{source_path.name} -> {target_path.name}')
        records.append({'source': str(source_path), 'target': str(target_path),
                        'accepted': bool(result.accepted), 'reason': result.reason,
                        'fitness': float(result.fitness),
                        'T_target_source': np.asarray(result.T_target_source).tolist()})
        verdict = 'accepted' if result.accepted else f'rejected ({result.reason})'
        print(f'[{i + 1}/{len(args.sources)}] {source_path.name} -> {target_path.name}: '
              f'{verdict}, fitness {result.fitness:.3f}')
    accepted = [k for k, r in enumerate(records) if r['accepted']]
    document: dict[str, Any] = {'registrations': records, 'extrinsic': None}
    try:
        calibration = calibrator.estimate(init)
    except InputError as exc:
        print(f'{PROG}: no extrinsic: {exc}', file=sys.stderr)
        if args.results is not None:
            _write_json(args.results, document)
        return 1
    if calibration is None:
        print(f'{PROG}: {len(accepted)} of {len(records)} registrations accepted, fewer than '
              f'--min-samples {args.min_samples}: no extrinsic (record more places'
              f'{"" if init is not None else ", or give the designed extrinsic as --init"})',
              file=sys.stderr)
        if args.results is not None:
            _write_json(args.results, document)
        return 1
    if calibration.start == 'guess':
        why = (f'fewer than --min-samples {args.min_samples}' if len(accepted) < args.min_samples
               else 'that disagree (their average would be neither)')
        print(f'{PROG}: {len(accepted)} of {len(records)} registrations accepted, {why}: the '
              'joint fit starts from --init alone and holds only if that is within a few '
              'voxels of the truth', file=sys.stderr)
    average, joint, final = calibration.average, calibration.joint, calibration.T_parent_child
    if average is not None:
        for k, used in zip(accepted, average.used):
            records[k]['used'] = bool(used)
    for k in accepted:
        rot, trans = relative_motion(final, np.asarray(records[k]['T_target_source']))
        records[k].update({'rotation_deviation_deg': float(rot),
                           'translation_deviation_m': float(trans)})
    document['extrinsic'] = extrinsic_dict(final, parent, child, average=average, joint=joint)
    if average is not None and joint is not None:
        moved = relative_motion(final, average.T_parent_child)
        document['extrinsic']['joint']['from_average'] = {
            'rotation_deg': round(float(moved[0]), 4), 'translation_m': round(float(moved[1]), 5)}
    _print_extrinsic(document['extrinsic'])
    if args.output is not None:
        from .data.io import write_text_whole

        _parent(args.output)
        write_text_whole(args.output, extrinsic_yaml(final, parent, child, average=average,
                                                     joint=joint))
        _log.info('wrote %s', args.output)
    if args.results is not None:
        _write_json(args.results, document)
    return 0


def _print_extrinsic(extrinsic: dict) -> None:
    import math

    t, q, rpy = (extrinsic[k] for k in ('translation', 'rotation', 'rpy'))
    parent, child = extrinsic['parent_frame'], extrinsic['child_frame']
    lines = [f'T_{parent}_{child} (p_{parent} = T p_{child}):',
             f"  translation [m]  x {t['x']:.4f}  y {t['y']:.4f}  z {t['z']:.4f}",
             f"  quaternion       x {q['x']:.5f}  y {q['y']:.5f}  z {q['z']:.5f}  w {q['w']:.5f}",
             f"  rpy [deg]        roll {math.degrees(rpy['roll']):.3f}  pitch "
             f"{math.degrees(rpy['pitch']):.3f}  yaw {math.degrees(rpy['yaw']):.3f}"]
    n = extrinsic.get('samples')
    if n is not None:
        se = ('' if n['rotation_standard_error_deg'] is None else
              f"; standard error {n['rotation_standard_error_deg']:.3g} deg, "
              f"{1e3 * n['translation_standard_error_m']:.3g} mm")
        lines.append(f"  average of {n['used']} of {n['total']} accepted registrations: spread "
                     f"{n['rotation_spread_deg']:.3g} deg, {1e3 * n['translation_spread_m']:.3g} "
                     f'mm (rms){se}')
    j = extrinsic.get('joint')
    if j is not None:
        sigma = ('' if j['rotation_jackknife_deg'] is None else
                 f", jackknife sigma {j['rotation_jackknife_deg']:.3g} deg, "
                 f"{1e3 * j['translation_jackknife_m']:.3g} mm")
        moved = j.get('from_average')
        shift = ('' if moved is None else f"; {moved['rotation_deg']:.3g} deg, "
                 f"{1e3 * moved['translation_m']:.3g} mm from the average")
        lines.append(f"  joint fit over {j['recordings']} recordings: {j['correspondences']} "
                     f"correspondences, rms {1e3 * j['rms_m']:.3g} mm{sigma}{shift}")
    lines.append(f"  {extrinsic['urdf']}")
    print('\n'.join(lines))


def _cmd_evaluate(args: argparse.Namespace) -> int:
    from .core import Registrar
    from .core.errors import InputError
    from .evaluation.evaluate import check_readable, evaluate, format_table, load_manifest

    config = _load_config(args)
    if args.output is not None:
        _writable(args.output, '--output')   # before the registrations, not after them
        _distinct_outputs([(args.output, '--output')],
                          [(args.manifest, 'the manifest'), (args.config, '--config')])

    def checked_pairs() -> list:
        # Before any registration, after the arguments' own checks (reading every cloud
        # takes a while): the pairs' files are neither outputs nor unreadable.
        pairs = load_manifest(_existing(args.manifest, 'manifest'))
        _distinct_outputs([(args.output, '--output')],
                          [(path, f'a file of pair {pair.name}') for pair in pairs
                           for path in (pair.source, pair.target, pair.gt_file)])
        check_readable(pairs)
        return pairs

    ablation_options = {'--ablation-checkpoint': args.ablation_checkpoints,
                        '--ablation-rows': args.ablation_rows,
                        '--ablation-data': args.ablation_data,
                        '--ablation-seeds': args.ablation_seeds}
    if args.ablation:
        from .evaluation import ablation, bench

        # The ablation picks its own data and inputs: these would be ignored silently.
        ignored = {'--baseline': args.baselines, '--synthetic': args.synthetic,
                   '--synthetic-seeds': args.synthetic_seeds, '--gravity': args.gravity,
                   '--height': args.height, '--baseline-voxel': args.baseline_voxel}
        given = [name for name, value in ignored.items() if value]
        if given:
            raise InputError(f'{given[0]} does not combine with --ablation (its rows choose '
                             'their own inputs; --ablation-data picks the data)')
        if args.target_voxel is not None and 'manifest' not in bench.parse_list(
                args.ablation_data or 'manifest'):
            raise InputError('--target-voxel applies to the manifest pairs only: add manifest '
                             'to --ablation-data')
        data = bench.parse_list(args.ablation_data or 'manifest')
        seeds = bench.parse_seeds(args.ablation_seeds or '1000:1005')
        groups = bench.parse_list(args.ablation_rows or ','.join(ablation.GROUPS))
        checkpoints = ablation.parse_checkpoints(args.ablation_checkpoints or ())
        manifest = None
        if args.manifest is not None and 'manifest' not in data:
            raise InputError(f'{args.manifest}: --ablation-data {",".join(data)} does not use '
                             'a manifest: leave it out, or add manifest to --ablation-data')
        if args.manifest is not None:
            checked_pairs()
            manifest = args.manifest
        progress = _Progress('ablation')
        try:
            report = ablation.run_ablation(
                config, manifest=manifest, data=data, seeds=seeds, groups=groups,
                checkpoints=checkpoints, target_voxel=args.target_voxel, criterion=args.criterion,
                command=[PROG, *args.argv], on_record=progress)
        finally:
            progress.close()
        _print_out(ablation.format_table(report))
        if args.output is not None:
            _write_json(args.output, report.to_dict())
            _log.info('wrote %s', args.output)
        return 0
    given = [name for name, value in ablation_options.items() if value]
    if given:
        raise InputError(f'{given[0]} needs --ablation')
    if args.synthetic_seeds is not None and args.synthetic is None:
        raise InputError('--synthetic-seeds needs --synthetic')
    if args.height and not args.gravity:
        raise InputError('--height needs --gravity')
    if args.baseline_voxel is not None and not args.baselines:
        raise InputError('--baseline-voxel sets the voxel of --baseline methods: give '
                         '--baseline too')
    if args.synthetic is not None and args.manifest is not None:
        raise InputError('evaluate: give a MANIFEST or --synthetic, not both')
    if args.manifest is None and args.synthetic is None:
        raise InputError('evaluate: give a MANIFEST or --synthetic (optional with --ablation)')
    registrar = Registrar(config)   # a checkpoint or device that fails says so before the reads
    if args.manifest is not None:
        pairs = checked_pairs()
    settings = {'config': config.to_dict(), 'command': [PROG, *args.argv]}
    gravity_down = None
    if args.gravity:
        from .evaluation.bench import target_down_vector

        gravity_down = target_down_vector(config)
    # Synthetic pairs are written to a folder that lives as long as the evaluation.
    folder = (tempfile.TemporaryDirectory(prefix='cross-pcr-evaluate-') if args.synthetic
              else contextlib.nullcontext())
    with folder as scratch:
        if args.synthetic is None:
            settings['manifest'] = str(args.manifest)
        else:
            from .evaluation import ablation, bench

            seeds = (bench.parse_seeds(args.synthetic_seeds) if args.synthetic_seeds
                     else bench.DEFAULT_SEEDS)
            data = ablation.synthetic_data(f'synthetic_{args.synthetic}', seeds, scratch)
            pairs = list(data.pairs)
            settings['synthetic'] = {'kind': args.synthetic, 'seeds': list(seeds),
                                     'title': data.title, 'skipped': list(data.skipped)}
            _log.info('%s', data.title)
        # At the sparser cloud's voxel where the target is downsampled (3DMatch-DD), as the
        # bench runs them: FPFH at 0.05 m on a 0.1 m target is a handicap.
        baseline_voxel = args.baseline_voxel or max(config.pyramid.voxel_size,
                                                    args.target_voxel or 0.0)
        progress = _Progress('evaluate')
        try:
            report = evaluate(
                pairs, registrar, target_voxel=args.target_voxel,
                baselines=tuple(dict.fromkeys(args.baselines)), baseline_voxel=baseline_voxel,
                criterion=args.criterion, on_record=progress, settings=settings,
                gravity_down=gravity_down, height=args.height)
        finally:
            progress.close()
    _print_out(format_table(report))
    if args.output is not None:
        _write_json(args.output, report.to_dict())
        _log.info('wrote %s', args.output)
    return 0


def _cmd_config(args: argparse.Namespace) -> int:
    config = _load_config(args)
    if args.format == 'json':
        print(json.dumps(config.to_dict(), indent=2))
    else:
        print(format_config_yaml(config), end='')
    return 0


def _cmd_bench(args: argparse.Namespace) -> int:
    from .evaluation import bench

    if args.output_dir is None:
        args.output_dir = Path('build/bench-quick' if args.quick else 'docs')
    _refuse_ignored_bench_options(args, bench)
    if args.replot:
        document = args.output_dir / bench.JSON_NAME
        try:
            data = json.loads(document.read_text())
        except (OSError, ValueError) as exc:
            print(f'{PROG} bench: error: cannot read {document}: {exc}', file=sys.stderr)
            return 2
        png = args.output_dir / bench.PLOT_NAME
        try:
            drawn = bench.write_plot(data, png)
        except (KeyError, TypeError, AttributeError) as exc:
            print(f'{PROG} bench: error: {document} is not a benchmarks.json of cross-pcr '
                  f'bench ({type(exc).__name__}: {exc})', file=sys.stderr)
            return 2
        if not drawn:
            print(f'{PROG} bench: error: no figure drawn (matplotlib missing, or no dataset '
                  f'with pairs in {document})', file=sys.stderr)
            return 2
        print(f'wrote {png}')
        return 0
    config = _load_config(args)
    _writable_folder(args.output_dir, '--output-dir')   # before the half hour of runs
    seeds = bench.QUICK_SEEDS if args.quick else bench.DEFAULT_SEEDS
    sfm_seeds = bench.QUICK_SFM_SEEDS if args.quick else None
    if args.synthetic_seeds is not None:
        seeds = bench.parse_seeds(args.synthetic_seeds)
        sfm_seeds = None
    voxels = bench.QUICK_TARGET_VOXELS if args.quick else bench.DEFAULT_TARGET_VOXELS
    if args.target_voxels is not None:
        voxels = bench.parse_voxels(args.target_voxels)
    rotations = bench.QUICK_ROTATIONS if args.quick else bench.DEFAULT_ROTATIONS
    if args.rotations is not None:
        rotations = args.rotations
    perturbation = (bench.DEFAULT_PERTURBATION if args.perturbation is None
                    else bench.parse_perturbation(args.perturbation))
    progress = _Progress('bench')
    try:
        report = bench.run_bench(
            data_dir=args.data,
            datasets=(bench.DATASET_GROUPS if args.datasets is None
                      else bench.parse_list(args.datasets)),
            methods=bench.METHODS if args.methods is None else bench.parse_list(args.methods),
            seeds=seeds, sfm_seeds=sfm_seeds, target_voxels=voxels, rotations=rotations,
            perturbation=perturbation,
            pair_names=None if args.pairs is None else bench.parse_list(args.pairs),
            config=config, quick=args.quick, command=[PROG, *args.argv], on_record=progress)
    finally:
        progress.close()
    print(bench.format_overview(report))
    markdown, document = bench.write_report(report, args.output_dir)
    print(f'wrote {markdown} and {document} ({report.wall_time_s:.0f} s)')
    return 0


def _refuse_ignored_bench_options(args: argparse.Namespace, bench) -> None:
    """An option of ``bench`` that the run would ignore is a user error, not a value recorded
    in the report's settings that did nothing."""
    from .core.errors import InputError

    # --quick stays: with --replot it picks the folder (build/bench-quick) as for a run.
    runs = {'--data': args.data, '--synthetic-seeds': args.synthetic_seeds,
            '--methods': args.methods, '--datasets': args.datasets, '--pairs': args.pairs,
            '--target-voxels': args.target_voxels, '--rotations': args.rotations,
            '--perturbation': args.perturbation, '--config': getattr(args, 'config', None),
            '--set': getattr(args, 'overrides', None)}
    if args.replot:
        given = [name for name, value in runs.items() if value not in (None, False, [])]
        if given:
            raise InputError(f'{given[0]} does not combine with --replot (it runs nothing: it '
                             'draws the figure of the benchmarks.json in --output-dir again)')
        return
    chosen = set(bench.DATASET_GROUPS if args.datasets is None
                 else bench.parse_list(args.datasets))
    real = {'real', 'real_rotated', '3dmatch_dd'}
    needs = {'--data': real, '--pairs': real, '--target-voxels': {'3dmatch_dd'},
             '--rotations': {'real_rotated'},
             '--synthetic-seeds': {'synthetic_lidar', 'synthetic_sfm'}}
    for option, datasets in needs.items():
        if runs[option] is not None and not chosen & datasets:
            raise InputError(f'{option} applies to the datasets {", ".join(sorted(datasets))}, '
                             'none of which --datasets selects')


def _cmd_scaling(args: argparse.Namespace) -> int:
    from .core.errors import InputError
    from .evaluation import scaling

    def sizes(text: str | None, default: tuple[int, ...]) -> tuple[int, ...]:
        if text is None:
            return default
        try:
            values = tuple(int(float(v)) for v in text.split(',') if v.strip())
        except (ValueError, OverflowError):   # 'inf' as well as 'many'
            values = ()
        if not values or min(values) < 100:
            raise InputError(f'sizes must be integers >= 100, got {text!r}')
        return values

    if args.repeats < 1:
        raise InputError('--repeats must be >= 1')
    # Names are checked before the sweeps: a typo would cost the whole run.
    backends = tuple(b.strip() for b in args.backends.split(',') if b.strip())
    rivals = tuple(r.strip() for r in args.rivals.split(',') if r.strip())
    from .core.config import FeatureConfig, leaf_specs
    known = next(spec.choices for spec in leaf_specs(FeatureConfig, 'features.')
                 if spec.key == 'features.backend')
    for kind, names, allowed in (('--backends', backends, known),
                                 ('--rivals', rivals, scaling.RIVALS)):
        unknown = [n for n in names if n not in allowed]
        if unknown:
            raise InputError(f'{kind}: unknown {unknown[0]!r}; one of {", ".join(allowed)}')
    _writable_folder(args.output_dir, '--output-dir')
    report = scaling.run_scaling(
        source_sizes=sizes(args.source_sizes, scaling.SOURCE_SIZES),
        map_sizes=sizes(args.map_sizes, scaling.MAP_SIZES), repeats=args.repeats,
        crop_radius=args.crop_radius or scaling.DEFAULT_CROP_RADIUS,
        config=_load_config(args), command=[PROG, *args.argv],
        backends=backends, rivals=rivals,
        on_point=lambda p: print(f'{p.sweep:10s} {p.size:>10,d} points  {p.latency_s:7.3f} s  '
                                 f'{p.peak_mib:7.0f} MiB  TE {p.translation_error_m:.3f} m',
                                 flush=True))
    for path in scaling.write_report(report, args.output_dir):
        print(f'wrote {path}')
    return 0


#: Defaults of `cross-pcr node-bench`: camera clouds at 30 Hz against a 1M-point map for 60 s.
NODE_BENCH_DURATION = 60.0
NODE_BENCH_RATE = 30.0
NODE_BENCH_MAP_POINTS = 1_000_000
NODE_BENCH_FRAMES = 60
NODE_BENCH_WIDTH, NODE_BENCH_HEIGHT = 640, 480
NODE_BENCH_SEED = 1


def _add_report_arguments(parser: argparse.ArgumentParser, stem: str, what: str, seeds: str,
                          kind: str) -> None:
    """``--output-dir`` (of ``stem``.md and .json) and ``--seeds`` of a simulated benchmark."""
    parser.add_argument('--output-dir', type=Path, default=Path('docs'),
                        help=f'folder of {stem}.md and {stem}.json (default docs)')
    parser.add_argument('--seeds', metavar='A:B', default=seeds,
                        help=f'{what}: A:B (A to B-1), a,b,c or n (default {seeds}, {kind})')


def add_node_bench_arguments(parser: argparse.ArgumentParser) -> argparse.ArgumentParser:
    """Add the ``node-bench`` options to ``parser`` (a subcommand's parser)."""
    parser.add_argument('--duration', type=float, default=NODE_BENCH_DURATION, metavar='S',
                        help=f'publishing time [s] (default: {NODE_BENCH_DURATION:g})')
    parser.add_argument('--rate', type=float, default=NODE_BENCH_RATE, metavar='HZ',
                        help=f'camera frame rate [Hz] (default: {NODE_BENCH_RATE:g})')
    parser.add_argument('--map-points', type=int, default=NODE_BENCH_MAP_POINTS, metavar='N',
                        help=f'points of the published map (default: {NODE_BENCH_MAP_POINTS})')
    parser.add_argument('--frames', type=int, default=NODE_BENCH_FRAMES, metavar='N',
                        help=f'distinct camera frames in the loop (default: {NODE_BENCH_FRAMES})')
    parser.add_argument('--width', type=int, default=NODE_BENCH_WIDTH, metavar='PX',
                        help=f'camera width [px] (default: {NODE_BENCH_WIDTH})')
    parser.add_argument('--height', type=int, default=NODE_BENCH_HEIGHT, metavar='PX',
                        help=f'camera height [px] (default: {NODE_BENCH_HEIGHT})')
    parser.add_argument('--unorganized', action='store_true',
                        help='publish only the finite points (1 x N) instead of the organised '
                             'H x W cloud with NaN')
    parser.add_argument('--seed', type=int, default=NODE_BENCH_SEED,
                        help=f'scene seed (default: {NODE_BENCH_SEED})')
    parser.add_argument('--domain-id', type=int, default=None,
                        help='ROS domain id of the node and the driver (default: from the '
                             'process id)')
    parser.add_argument('--timeout', type=float, default=180.0, metavar='S',
                        help='limit of each wait: node start, map preparation, drain [s]')
    parser.add_argument('--param', action='append', metavar='NAME:=VALUE',
                        help="one more node parameter, after the benchmark's own (repeatable; "
                             'e.g. prior.mode:=restrict to compare a setting back to back)')
    parser.add_argument('--output-dir', type=Path, default=Path('docs'), metavar='DIR',
                        help='folder of node_throughput.json and node_throughput.md '
                             '(default: docs)')
    return parser


def _cmd_calibration_bench(args: argparse.Namespace) -> int:
    from .core.errors import InputError
    from .evaluation import bench, calibration

    args.seeds = bench.parse_seeds(args.seeds)
    path = args.config
    args.config = _load_config(args)
    args.keep_prior = _kept_prior(args.overrides, path, args.config)   # as calibrate keeps it
    if args.places < 1:
        raise InputError(f'--places must be at least 1, got {args.places}')
    if getattr(args, 'output_dir', None) is not None:
        _writable_folder(args.output_dir, '--output-dir')   # before the runs, not after
    return calibration.run_from_args(args)


def _cmd_motion_bench(args: argparse.Namespace) -> int:
    from .core.errors import InputError
    from .evaluation import motion

    args.config = _load_config(args)
    if args.frames < 2 or not 0 < args.rate < math.inf:
        raise InputError(f'need --frames >= 2 and a finite --rate > 0, got {args.frames}, '
                         f'{args.rate}')
    if getattr(args, 'output_dir', None) is not None:
        _writable_folder(args.output_dir, '--output-dir')
    return motion.run_from_args(args)


def _cmd_node_bench(args: argparse.Namespace) -> int:
    from .core.errors import InputError
    from .evaluation import node_bench

    # A minute of simulation and a node start come first: refuse what would fail after them.
    for name in ('duration', 'rate', 'timeout'):
        value = getattr(args, name)
        if not 0 < value < math.inf:
            raise InputError(f'--{name} must be a finite number > 0, got {value}')
    if args.output_dir is not None:
        _writable_folder(args.output_dir, '--output-dir')
    return node_bench.run_from_args(args)


def _cmd_synth(args: argparse.Namespace) -> int:
    from .core.errors import InputError
    from .model import data

    overrides = dict(args.data_overrides)
    if args.kind is not None:
        if overrides.get('kind', args.kind) != args.kind:
            raise InputError(f'synth: --kind {args.kind} and --set kind={overrides["kind"]} '
                             'disagree: give one')
        overrides['kind'] = args.kind
    config = data.DataConfig().replace(**overrides)
    _writable_folder(args.out, '--out')   # before the samples are made
    if args.rotation is not None:
        config = config.replace(rotation=args.rotation)
    augment = not args.no_augment
    if args.real is not None:
        if args.seeds is not None:
            raise InputError('synth --from takes every pair of its folder: leave out --seeds')
        dataset = data.open_dataset(args.real, config, augment=augment,
                                    seed=0 if args.seed is None else args.seed)
        if not isinstance(dataset, data.RealPairDataset):
            raise InputError(f'--from {args.real}: expected a 3DMatch or 3DCSR folder')
        seeds = None
    else:
        if args.seeds is None:
            raise InputError('synth: give --seeds A:B (or --from DIR)')
        if args.seed is not None:
            raise InputError('synth --seed seeds the augmentation of --from pairs; a synthetic '
                             'sample is drawn from its own seed (--seeds)')
        seeds = data.parse_seeds(args.seeds)
        clash = data.split_overlap(seeds, 'test')
        if clash:
            _log.warning('%d of the seeds are benchmark test seeds (1000-1099)', len(clash))
        dataset = data.SyntheticPairDataset(seeds, config, augment=augment)
    log = args.out / 'synth.json'
    document = {'invocations': []}
    if log.exists():
        # Checked before the samples are made, not after.
        try:
            document = json.loads(log.read_text())
            if not isinstance(document, dict) or not isinstance(document.get('invocations'),
                                                                 list):
                raise ValueError('no list of invocations')
        except (OSError, ValueError) as exc:
            raise InputError(f'{log}: not a log of cross-pcr synth ({exc}); move it away to '
                             'start a new log') from exc
    bar, lines = ProgressBar(len(dataset), 'pair', label='synth'), []

    def on_sample(done: int, total: int, sample: Any) -> None:
        bar.update(done, sample.name, total=total)
        lines.append(sample.name)

    try:
        paths = data.write_samples(dataset, args.out, on_sample=on_sample,
                                   overwrite=args.overwrite)
    finally:
        bar.close()
    document['invocations'].append({
        'command': [PROG, *args.argv], 'version': __version__, 'data_config': config.to_dict(),
        'augment': augment, 'from': None if args.real is None else str(args.real),
        'seeds': None if seeds is None else [min(seeds), max(seeds) + 1],
        'written': len(lines), 'kept': len(paths) - len(lines)})
    _write_json(log, document)
    print(f'{len(paths)} samples in {args.out} ({len(lines)} written)')
    return 0


def _cmd_train(args: argparse.Namespace) -> int:
    import os

    from .model import train as training
    from .model.data import DataConfig
    from .model.network import ModelConfig

    model_config = None
    if args.model_overrides:
        # Fine-tuning (--init): the overrides change the checkpoint's model, not the defaults.
        from .model.checkpoint import stored_model_config

        base = ModelConfig()
        last = Path(args.out) / 'checkpoints' / 'last.pt'
        if args.resume and last.is_file():
            # A resumed run compares it with the model it was started with, which its last
            # checkpoint holds (the --init file, ignored then, may have moved since).
            base = stored_model_config(last)
        elif args.init:
            base = stored_model_config(args.init)
        model_config = base.replace(**dict(args.model_overrides))
    config = training.train_config_from(
        data=str(args.data), val_data=None if args.val_data is None else str(args.val_data),
        out=str(args.out), epochs=args.epochs, lr=args.lr, lr_decay=args.lr_decay,
        rotation=args.rotation, max_rotation_deg=args.max_rotation, device=args.device,
        resume=args.resume, init=args.init, max_steps=args.max_steps, seed=args.seed,
        val_every=args.val_every, val_pairs=args.val_pairs, rr_pairs=args.rr_pairs,
        workers=args.workers, threads=args.threads)
    from .core import parallel

    previous_threads = parallel.thread_override()
    if args.threads and args.threads > 0:
        # The data's KD-tree queries follow it too (the pool of cross_pcr_ros.core.parallel),
        # for this command only.
        parallel.set_max_threads(args.threads)
    main_rank = int(os.environ.get('RANK', '0')) == 0
    bar = ProgressBar(None, 'step', label='train') if main_rank else None

    def on_step(step: int, total: int, record: dict) -> None:
        if bar.done == 0 and step > 1:
            # A resumed run: its rate counts from the step it resumed at.
            bar.done = step - 1
            bar.restart_rate()
        bar.update(step, f'epoch {record["epoch"]}, loss {record["loss"]:.4f}', total=total)

    data_overrides = dict(args.data_overrides)
    # A real pair's own augmentation turns the source too: by the rotation asked for, unless
    # --data-set names another (a yaw-only run must not get SO(3) turns from its data).
    if 'rotation' not in data_overrides:   # a rotation --data-set names keeps its own angle
        if args.rotation is not None:
            data_overrides['rotation'] = args.rotation
        if args.max_rotation is not None:
            data_overrides.setdefault('max_rotation_deg', args.max_rotation)
    try:
        result = training.train(
            config, model_config=model_config,
            loss_config=training.loss_config_from(dict(args.loss_overrides)),
            data_config=DataConfig().replace(**data_overrides),
            command=[PROG, *args.argv], on_step=on_step if main_rank else None)
    finally:
        parallel.set_max_threads(previous_threads)
        if bar is not None:
            bar.close()
    if main_rank:
        best = result.best
        scores = ', '.join(f'{k} {best[k]:.3f}' for k in (
            'patch_inlier_ratio', 'inlier_ratio', 'feature_matching_recall',
            'registration_recall')
            if isinstance(best.get(k), float) and best[k] == best[k])
        print(f'{result.steps} steps; run folder {result.run_dir}'
              + (f'; best: {scores}' if scores else ''))
    return 0


def format_config_yaml(config: Any) -> str:
    """Commented YAML of a :class:`~cross_pcr_ros.core.RegistrarConfig`.

    Each leaf is preceded by its description (meaning, unit, range) and, where the value differs
    from the default, the default. The text loads back with ``RegistrarConfig.from_yaml``.
    """
    from .core.config import RegistrarConfig, leaf_specs

    values = config.flat()
    lines = ['# Cross-PCR registrar configuration (load with --config FILE).',
             '# [voxels] lengths are multiples of pyramid.voxel_size.']
    opened: list[str] = []
    for spec in leaf_specs(RegistrarConfig):
        parts = spec.key.split('.')
        sections = parts[:-1]
        common = 0
        while (common < min(len(opened), len(sections))
               and opened[common] == sections[common]):
            common += 1
        for depth in range(common, len(sections)):
            indent = '  ' * depth
            doc = _section_doc(RegistrarConfig, sections[:depth + 1])
            lines.append('')
            if doc:
                lines.extend(_comment(doc, indent))
            lines.append(f'{indent}{sections[depth]}:')
        if not sections and opened:
            lines.append('')
        opened = sections
        indent = '  ' * len(sections)
        value = values[spec.key]
        text = spec.describe()
        if value != spec.default:
            text += f' Default: {_yaml_scalar(spec.default)}.'
        lines.extend(_comment(text, indent))
        lines.append(f'{indent}{parts[-1]}: {_yaml_scalar(value)}')
    return '\n'.join(lines) + '\n'


# -- helpers --------------------------------------------------------------------------------------
def _load_config(args: argparse.Namespace) -> Any:
    from .core.config import RegistrarConfig

    config = RegistrarConfig()
    if args.config is not None:
        config = RegistrarConfig.from_yaml(_existing(args.config, '--config'))
    if args.overrides:
        config = config.replace(**dict(args.overrides))
    return config


def _parse_override(text: str) -> tuple[str, Any]:
    import yaml

    key, sep, raw = text.partition('=')
    key = key.strip()
    if not sep or not key:
        raise argparse.ArgumentTypeError(f'expected KEY=VALUE, got {text!r}')
    raw = raw.strip()
    from .core.config import yaml_error, yaml_load

    try:
        value = yaml_load(raw) if raw else ''
    except yaml.YAMLError as exc:
        raise argparse.ArgumentTypeError(f'cannot parse the value of {key}: '
                                         f'{yaml_error(exc)}') from None
    if isinstance(value, bool) and raw.lower() not in ('true', 'false'):
        # Keep off, no, on and yes the strings they are here (YAML 1.2 reads only true/false
        # as booleans; a ROS parameter file reads them too, but every key that takes one of
        # these words takes it as a string: sparse.second_order=off).
        value = raw
    return key, value


#: Options whose value is a vector ``X,Y,Z`` (see :func:`_glue_negative_vectors`).
VECTOR_OPTIONS = ('--gravity',)


def _glue_negative_vectors(argv: list[str]) -> list[str]:
    """``--gravity -0.1,0.99,0.05`` as ``--gravity=-0.1,0.99,0.05``: argparse takes a value
    that starts with ``-`` and is not a plain number for an option (an IMU's down vector often
    has a negative first component)."""
    out: list[str] = []
    args = iter(argv)
    for item in args:
        if item == '--':
            out.append(item)
            out.extend(args)
            break
        if item in VECTOR_OPTIONS:
            value = next(args, None)
            if value is not None and re.match(r'-[\d.]', value) and ',' in value:
                out.append(f'{item}={value}')
                continue
            out.append(item)
            if value is not None:
                out.append(value)
            continue
        out.append(item)
    return out


def _vector3(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(','))
    except ValueError:
        values = ()
    if len(values) != 3 or not all(abs(v) < float('inf') for v in values) \
            or not any(values):
        raise argparse.ArgumentTypeError(f'expected three finite numbers X,Y,Z not all zero, '
                                         f'got {text!r}')
    return values  # type: ignore[return-value]


def _finite_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not abs(value) < float('inf'):
        raise argparse.ArgumentTypeError(f'expected a finite number, got {text!r}')
    return value


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected a number, got {text!r}') from None
    if not value > 0 or value == float('inf'):
        raise argparse.ArgumentTypeError(f'expected a positive number, got {text!r}')
    return value


def _existing(path: Path, what: str) -> Path:
    from .core.errors import InputError

    if not path.exists():
        raise InputError(f'{what} file not found: {path}')
    if not path.is_file():
        raise InputError(f'{what} is not a file: {path}')
    return path


def _kept_prior(overrides, path, config, *, named: Sequence[str] = ()) -> list[str]:
    """The ``prior.*`` keys a calibration keeps instead of its own prior: those given with
    ``--set`` (``overrides``, ``(key, value)`` pairs), and those the ``--config`` file at
    ``path`` chose (:func:`_chosen_prior`, ``config`` what it loaded to) unless a flag
    ``named`` them."""
    from .core.extrinsics import CALIBRATION_PRIOR_KEYS

    given = [key for key, _ in overrides if key in CALIBRATION_PRIOR_KEYS]
    chosen = [k for k in _chosen_prior(path, config) if k not in named]
    return list(dict.fromkeys(given + chosen))


def _chosen_prior(path, config) -> list[str]:
    """The ``prior.*`` keys that a ``--config`` file chose (``config`` is what it loaded to):
    a plain config file's values that differ from the library's defaults; a ROS 2 parameter
    file's (the node's) that it sets and that differ from the node's defaults, as the node
    reads it (its ``prior.mode: track`` is the node's default, not a choice, and a file that
    leaves the prior out chooses none)."""
    from .core.config import (is_ros_parameter_file, load_yaml_tree, NODE_CORE_DEFAULTS,
                              RegistrarConfig)
    from .core.extrinsics import CALIBRATION_PRIOR_KEYS, prior_keys_set

    if path is None or not is_ros_parameter_file(path):
        return prior_keys_set(config, RegistrarConfig())
    given = load_yaml_tree(path).get('prior', {})
    node = RegistrarConfig().replace(**NODE_CORE_DEFAULTS).flat()
    values = config.flat()
    return [k for k in CALIBRATION_PRIOR_KEYS
            if k.split('.', 1)[1] in given and values[k] != node[k]]


def _calibration_radii(args: argparse.Namespace) -> tuple[float, float]:
    """``calibrate``'s --radius-m / --radius-deg, the core's defaults where not given."""
    from .core.extrinsics import CALIBRATION_RADIUS_DEG, CALIBRATION_RADIUS_M

    return (CALIBRATION_RADIUS_M if args.radius_m is None else args.radius_m,
            CALIBRATION_RADIUS_DEG if args.radius_deg is None else args.radius_deg)


def _distinct_outputs(outputs: list[tuple[Path | None, str]],
                      inputs: list[tuple[Path | None, str]]) -> None:
    """Refuse two outputs that are one file, and an output that is one of the inputs (it would
    be overwritten). ``None`` paths (not given) are left out."""
    from .core.errors import InputError

    seen: list[tuple[Path, str, bool]] = []
    for path, what, is_output in ([(p, w, True) for p, w in outputs]
                                  + [(p, w, False) for p, w in inputs]):
        if path is None:
            continue
        for other, other_what, other_output in seen:
            if not (is_output or other_output) or not _same_file(path, other):
                continue
            if is_output and other_output:
                raise InputError(f'{other_what} and {what} are the same file ({path}): one '
                                 'would replace the other')
            raise InputError(f'{other_what} is {what} ({path}): writing it would overwrite '
                             f'{what}')
        seen.append((path, what, is_output))


def _same_file(a: Path, b: Path) -> bool:
    import os

    try:
        if a.exists() and b.exists():
            return os.path.samefile(a, b)
        return a.resolve() == b.resolve()
    except (OSError, RuntimeError):   # a symlink loop: the write reports it, with the path
        return False


def _writable(path: Path, what: str, extensions: tuple[str, ...] | None = None) -> None:
    """Refuse an output path that cannot be written, before any work is done: a wrong
    extension, an existing folder, a parent that is a file or not writable."""

    from .core.errors import InputError

    if path.is_dir():
        raise InputError(f'{what}: {path} is a folder')
    if extensions is not None and path.suffix.lower() not in extensions:
        raise InputError(f'{what}: unknown extension {path.suffix or "(none)"!r} of {path} '
                         f'(expected one of {", ".join(extensions)})')
    from .data.io import written_in_place

    if written_in_place(path):
        return   # /dev/stdout or a pipe: written to as it is, its folder is not written
    _creatable(path.parent, what, f'the folder of {path}')


def _writable_folder(path: Path, what: str) -> None:
    """Refuse an output folder that is a file, or that cannot be created or written."""
    from .core.errors import InputError

    if path.exists() and not path.is_dir():
        raise InputError(f'{what}: {path} is a file, not a folder')
    _creatable(path, what, str(path))


def _creatable(folder: Path, what: str, name: str) -> None:
    """Refuse a ``folder`` (``name`` in the message) whose nearest existing ancestor is a file
    or not writable: it could not be created or written into."""
    import os

    from .core.errors import InputError

    parent = folder
    while not parent.exists():
        parent = parent.parent
    if not parent.is_dir():
        raise InputError(f'{what}: cannot create {name}: {parent} is a file')
    if not os.access(parent, os.W_OK):
        raise InputError(f'{what}: {parent} is not writable')


def _print_out(text: str) -> None:
    """Print ``text``; a reader that closed the pipe (``| head``) ends the printing, not the
    command: the output file of a run of many minutes is still written."""
    try:
        print(text, flush=True)
    except BrokenPipeError:
        # Later writes to stdout (and the interpreter's flush at exit) go nowhere.
        devnull = os.open(os.devnull, os.O_WRONLY)
        try:
            os.dup2(devnull, sys.stdout.fileno())
        finally:
            os.close(devnull)
        _log.info('standard output was closed: the rest of the printout is left out')


def _write_json(path: Path, document: Any) -> None:
    """Write a JSON document whole or not at all (through a file beside it): an interrupted
    write leaves the previous document."""
    from .data.io import write_text_whole

    _parent(path)
    write_text_whole(path, json.dumps(document, indent=2) + '\n')


def _parent(path: Path) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)


def _fail(message: str) -> int:
    print(f'{PROG}: error: {message}', file=sys.stderr)
    return 2


def _yaml_scalar(value: Any) -> str:
    # JSON scalars and lists are valid YAML, and quoting keeps strings such as 'off' strings.
    return json.dumps(value)


def _comment(text: str, indent: str) -> list[str]:
    return textwrap.wrap(text, width=99, initial_indent=indent + '# ',
                         subsequent_indent=indent + '# ')


def _section_doc(root: type, path: list[str]) -> str:
    node: Any = root()
    for name in path:
        node = getattr(node, name, None)
    if node is None or not dataclasses.is_dataclass(node):
        return ''
    return (type(node).__doc__ or '').strip().split('\n')[0]


class _CliHandler(logging.StreamHandler):
    """Marks the handler the CLI installs, so that it removes only its own."""


def _configure_logging(verbosity: int) -> logging.Handler:
    handler = _CliHandler(sys.stderr)
    handler.setFormatter(logging.Formatter('%(levelname)s %(name)s: %(message)s'))
    logger = logging.getLogger('cross_pcr_ros')
    for old in [h for h in logger.handlers if isinstance(h, _CliHandler)]:
        logger.removeHandler(old)
    logger.addHandler(handler)
    logger.setLevel(logging.DEBUG if verbosity >= 2 else
                    logging.INFO if verbosity == 1 else logging.WARNING)
    return handler


class _Progress:
    """Per-registration progress on stderr (:class:`~cross_pcr_ros.progress.ProgressBar`)."""

    def __init__(self, label: str) -> None:
        self._bar = ProgressBar(None, 'reg', label=label, interval=0.0)

    def __call__(self, done: int, total: int, record: Any) -> None:
        status = 'ok' if record.success else 'fail'
        self._bar.update(done, f'{record.name} {record.method}: {status}, RE '
                               f'{record.rotation_error_deg:.2f} deg, TE '
                               f'{record.translation_error:.3f} m, {record.time_s:.2f} s',
                         total=total)

    def close(self) -> None:
        self._bar.close()


if __name__ == '__main__':
    sys.exit(main())
