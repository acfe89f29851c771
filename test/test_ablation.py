"""The ablation study of ``cross-pcr evaluate --ablation`` (paper Table 6).

Rows are checked against the config objects they produce and against what the registrar really
does with them (spies on the matching stages); the runs use a fake registrar, a small synthetic
pair or one real pair.
"""

import json
from pathlib import Path

import numpy as np
import pytest

import cross_pcr_ros.core
from cross_pcr_ros import cli
from cross_pcr_ros.core import matching, Registrar, RegistrarConfig, RegistrationResult
from cross_pcr_ros.core.errors import InputError
from cross_pcr_ros.evaluation import ablation
from cross_pcr_ros.evaluation.evaluate import summarize_records

REPO = Path(__file__).resolve().parents[1]
DATA = REPO.parent / 'shared' / 'data'
needs_data = pytest.mark.skipif(not (DATA / 'manifest.json').exists(),
                                reason='shared data folder not found')
#: Caps that keep one registration of the small synthetic pair around a second.
SMALL = {'pyramid.max_dense_points': 1500, 'pyramid.max_sparse_points': 150}
LABELS = ['KPConv-FPN encoder', 'density-robust encoder*', 'w/o loose generation (one-to-one)',
          'w/ loose generation*', 'w/o strict selection', 'w/ strict selection*',
          'one-stage matching', 'two-stage matching*']


def _diff(config, base):
    before = base.flat()
    return {k: v for k, v in config.flat().items() if before[k] != v}


@pytest.fixture(scope='module')
def small_pair():
    from cross_pcr_ros.data import synthetic

    return synthetic.make_cross_source_pair(1000, target_sensor='lidar', width=160, height=120,
                                            fx=131.25)


def _small_maker(small_pair):
    def make(sensor, seed):
        assert sensor == 'lidar' and seed >= 1000
        return small_pair
    return make


class Spy:
    """Records the calls of some matching functions and passes them through."""

    def __init__(self, monkeypatch, *names):
        self.calls = {name: [] for name in names}
        for name in names:
            original = getattr(matching, name)

            def wrapper(*args, _name=name, _original=original, **kwargs):
                out = _original(*args, **kwargs)
                self.calls[_name].append((args, kwargs, out))
                return out
            monkeypatch.setattr(matching, name, wrapper)


class FakeRegistrar:
    """Answers the ground truth of the pair it is given (``T``) with 10 exact matches."""

    T = np.eye(4)
    made = []

    def __init__(self, config):
        self.config = config
        type(self).made.append(config)

    def register(self, source, target, *, init_T_target_source=None):
        src = np.asarray(source[:10], dtype=np.float32)
        return RegistrationResult(
            T_target_source=np.array(self.T), fitness=1.0, inlier_rmse=0.0,
            correspondence_set=np.stack([np.arange(10), np.arange(10)], axis=1),
            source_points=src, target_points=src.copy(), inlier_mask=np.ones(10, bool),
            num_hypotheses=1, score=1.0, accepted=True, reason='ok',
            timings_ms={'total': 1.0})


@pytest.fixture(autouse=True)
def no_default_weights(monkeypatch, tmp_path):
    """The DRE row falls back to the package's default weights: make sure there are none."""
    try:
        import cross_pcr_ros.model.extractor as extractor
    except ImportError:  # no torch: the encoder rows are skipped for that reason
        return
    monkeypatch.setattr(extractor, 'DEFAULT_CHECKPOINT', tmp_path / 'weights' / 'default.pt')


@pytest.fixture
def manifest(tmp_path):
    points = np.random.default_rng(0).uniform(-1, 1, (200, 3)).astype(np.float32)
    np.save(tmp_path / 'a.npy', points)
    path = tmp_path / 'manifest.json'
    path.write_text(json.dumps([{'name': 'p0', 'source': 'a.npy', 'target': 'a.npy',
                                 'gt': np.eye(4).tolist()},
                                {'name': 'p1', 'source': 'a.npy', 'target': 'a.npy',
                                 'gt': np.eye(4).tolist()}]))
    return path


# -- rows and their configs -----------------------------------------------------------------------
def test_rows_change_exactly_their_component():
    base = RegistrarConfig()
    rows = {r.key: r for r in ablation.ablation_rows(base)}
    assert [r.number for r in rows.values()] == list(range(1, 9))
    assert [r.label for r in rows.values()] == LABELS
    assert _diff(rows['one_to_one'].config(base), base) == {'sparse.top_k': 1, 'dense.top_k': 1}
    assert _diff(rows['no_strict_selection'].config(base), base) == {
        'sparse.spectral': False, 'sparse.second_order': 'off', 'dense.second_order': 'hadamard'}
    assert _diff(rows['one_stage'].config(base), base) == {'dense.enabled': False}
    for key in ('loose_generation', 'strict_selection', 'two_stage'):
        assert rows[key].starred and rows[key].config(base) == base
    assert not any(rows[k].starred for k in ('one_to_one', 'no_strict_selection', 'one_stage'))


def test_rows_are_relative_to_the_callers_config():
    base = RegistrarConfig().replace(**{'sparse.top_k': 5, 'sparse.mutual': True,
                                        'sparse.second_order': 'product', 'seed': 3})
    rows = {r.key: r for r in ablation.ablation_rows(base)}
    one = rows['one_to_one'].config(base)
    assert (one.sparse.top_k, one.dense.top_k, one.sparse.mutual, one.seed) == (1, 1, False, 3)
    loose = rows['strict_selection'].config(base)
    assert loose.sparse.top_k == 5 and loose.sparse.mutual
    # The dense groups keep the full method's consistency mode: only the sparse stage changes.
    strict = rows['no_strict_selection'].config(base)
    assert strict.dense.second_order == 'product' and strict.sparse.second_order == 'off'
    only = [r.key for r in ablation.ablation_rows(base, groups=['stage', 'loose'])]
    assert only == ['one_to_one', 'loose_generation', 'one_stage', 'two_stage']
    with pytest.raises(InputError, match='nope'):
        ablation.ablation_rows(base, groups=['nope'])


def test_one_to_one_row_yields_top1_candidates(monkeypatch, small_pair):
    base = RegistrarConfig().replace(**SMALL)
    rows = {r.key: r for r in ablation.ablation_rows(base, groups=['loose'])}
    for key, k in (('one_to_one', 1), ('loose_generation', 3)):
        spy = Spy(monkeypatch, 'topk_candidates')
        Registrar(rows[key].config(base)).register(small_pair.source, small_pair.target)
        calls = spy.calls['topk_candidates']
        assert len(calls) == 2  # sparse, then dense
        for args, _, (pairs, _) in calls:
            assert args[2] == k
            per_source = np.bincount(pairs[:, 0])
            assert per_source.max() == k
            if k == 1:  # one candidate per source point, every source point matched
                assert len(pairs) == len(args[0])


def test_strict_row_switches_the_sparse_stage_only(monkeypatch, small_pair):
    base = RegistrarConfig().replace(**SMALL)
    row = {r.key: r for r in ablation.ablation_rows(base)}['no_strict_selection']
    spy = Spy(monkeypatch, 'spectral_scores', 'refine_sparse', 'dense_groups')
    Registrar(row.config(base)).register(small_pair.source, small_pair.target)
    assert spy.calls['spectral_scores'] == []
    assert spy.calls['refine_sparse'][0][0][-1] == 'off'
    assert spy.calls['dense_groups'][0][0][6] == 'hadamard'


@pytest.mark.parametrize('sparse_mode, dense_mode, expected', [
    ('off', 'sparse', 'off'),          # default: the dense groups follow sparse.second_order
    ('product', 'sparse', 'product'),
    ('off', 'hadamard', 'hadamard'),   # pinned
    ('hadamard', 'off', 'off'),
])
def test_dense_second_order_switch(monkeypatch, small_pair, sparse_mode, dense_mode, expected):
    config = RegistrarConfig().replace(**SMALL, **{'sparse.second_order': sparse_mode,
                                                   'dense.second_order': dense_mode})
    spy = Spy(monkeypatch, 'refine_sparse', 'dense_groups')
    Registrar(config).register(small_pair.source, small_pair.target)
    assert spy.calls['refine_sparse'][0][0][-1] == sparse_mode
    assert spy.calls['dense_groups'][0][0][6] == expected


def test_one_stage_row_has_no_dense_groups(monkeypatch, small_pair):
    base = RegistrarConfig().replace(**SMALL)
    row = {r.key: r for r in ablation.ablation_rows(base)}['one_stage']
    spy = Spy(monkeypatch, 'dense_groups')
    result = Registrar(row.config(base)).register(small_pair.source, small_pair.target)
    assert spy.calls['dense_groups'] == []
    assert 'dense' not in result.timings_ms and result.num_hypotheses > 0


# -- encoder rows ---------------------------------------------------------------------------------
def test_encoder_rows_without_checkpoints_say_why(tmp_path):
    rows = {r.key: r for r in ablation.ablation_rows(RegistrarConfig(), groups=['encoder'])}
    fpn, dre = rows['kpconv_fpn'], rows['dre']
    assert 'no checkpoint' in fpn.skip_reason and 'fpn=PATH' in fpn.skip_reason
    pytest.importorskip('torch')
    assert 'no checkpoint' in dre.skip_reason and 'dre=PATH' in dre.skip_reason
    assert 'default.pt' in dre.skip_reason
    missing = tmp_path / 'gone.pt'
    rows = ablation.ablation_rows(RegistrarConfig(), groups=['encoder'],
                                  checkpoints={'fpn': missing})
    assert 'no file at' in rows[0].skip_reason and 'gone.pt' in rows[0].skip_reason
    with pytest.raises(InputError, match='unknown ablation checkpoint'):
        ablation.ablation_rows(RegistrarConfig(), checkpoints={'pointnet': missing})


def test_skipped_rows_are_reported_not_dropped(manifest, monkeypatch):
    FakeRegistrar.made = []
    report = ablation.run_ablation(RegistrarConfig(), manifest=manifest,
                                   registrar_factory=FakeRegistrar)
    assert [r.row.label for r in report.rows] == LABELS
    status = {r.row.key: r.status for r in report.rows}
    assert status == {'kpconv_fpn': 'skipped', 'dre': 'skipped', 'one_to_one': 'ran',
                      'loose_generation': 'ran', 'no_strict_selection': 'ran',
                      'strict_selection': 'shared', 'one_stage': 'ran', 'two_stage': 'shared'}
    # One registrar per distinct config; the starred rows share the run of row 4.
    assert len(FakeRegistrar.made) == 4
    assert report.row('two_stage').same_as == 4
    assert report.row('two_stage').reports == report.row('loose_generation').reports
    text = ablation.format_table(report)
    lines = {line.split()[0]: line for line in text.splitlines() if line[:1].isdigit()}
    assert 'skipped: no checkpoint' in lines['1)'] and 'fpn=PATH' in lines['1)']
    assert 'skipped: no checkpoint' in lines['2)']
    assert '100.0' in lines['3)'] and 'same run as row 4' in lines['6)']
    doc = json.loads(json.dumps(report.to_dict()))
    rows = {r['key']: r for r in doc['rows']}
    assert rows['dre']['status'] == 'skipped' and 'no checkpoint' in rows['dre']['reason']
    assert rows['one_stage']['config_diff'] == {'dense.enabled': False}
    summary = rows['one_to_one']['results']['manifest']['summary']
    records = report.row('one_to_one').reports['manifest'].records
    assert summary == summarize_records(records).to_dict()
    assert summary['num_pairs'] == 2 and summary['registration_recall'] == 1.0
    assert {'environment', 'criterion', 'datasets', 'config'} <= set(doc)


def _tiny_checkpoint(path, encoder, voxel=0.05):
    torch = pytest.importorskip('torch')
    from cross_pcr_ros.model.checkpoint import save_checkpoint
    from cross_pcr_ros.model.network import CrossPCRNet, ModelConfig

    config = ModelConfig(voxel_size=voxel, widths=(8, 16, 16), dense_dim=8, norm_groups=4,
                         d_model=16, num_heads=2, d_ffn=32, attention_blocks=('self', 'cross'),
                         sparse_dim=16, max_keys=64, encoder=encoder)
    torch.manual_seed(0)
    return save_checkpoint(path, CrossPCRNet(config), config)


def test_encoder_rows_check_the_checkpoint(tmp_path):
    dre = _tiny_checkpoint(tmp_path / 'dre.pt', 'dre')
    coarse = _tiny_checkpoint(tmp_path / 'fpn.pt', 'kpconv_fpn', voxel=0.1)
    garbage = tmp_path / 'garbage.pt'
    garbage.write_bytes(b'not a checkpoint at all')
    base = RegistrarConfig()
    rows = ablation.ablation_rows(base, groups=['encoder'],
                                  checkpoints={'fpn': dre, 'dre': garbage})
    assert 'holds a dre encoder, this row needs kpconv_fpn' in rows[0].skip_reason
    assert 'garbage.pt' in rows[1].skip_reason
    fpn_row, dre_row = ablation.ablation_rows(base, groups=['encoder'],
                                              checkpoints={'fpn': coarse, 'dre': dre})
    assert fpn_row.skip_reason is None and dre_row.skip_reason is None
    # The checkpoint's pyramid comes along (the network runs only at the voxel it learned).
    assert _diff(fpn_row.config(base), base) == {
        'features.backend': 'learned', 'features.checkpoint': str(coarse),
        'pyramid.voxel_size': 0.1}
    assert _diff(dre_row.config(base), base) == {
        'features.backend': 'learned', 'features.checkpoint': str(dre)}
    # A config that already runs the learned backend lends its checkpoint to the DRE row.
    learned = base.replace(**{'features.backend': 'learned', 'features.checkpoint': str(dre)})
    row = ablation.ablation_rows(learned, groups=['encoder'])[1]
    assert row.skip_reason is None and row.config(learned) == learned


def test_encoder_rows_run_with_checkpoints(tmp_path, small_pair):
    checkpoints = {'dre': _tiny_checkpoint(tmp_path / 'dre.pt', 'dre'),
                   'fpn': _tiny_checkpoint(tmp_path / 'fpn.pt', 'kpconv_fpn')}
    base = RegistrarConfig().replace(**SMALL, **{'features.device': 'cpu'})
    seen = []
    report = ablation.run_ablation(base, data=['synthetic_lidar'], seeds=[1000],
                                   groups=['encoder'], checkpoints=checkpoints,
                                   make_pair=_small_maker(small_pair),
                                   on_record=lambda done, total, r: seen.append((done, total,
                                                                                 r.method)))
    assert [r.status for r in report.rows] == ['ran', 'ran']
    assert seen == [(1, 2, 'kpconv_fpn'), (2, 2, 'dre')]
    for result in report.rows:
        assert result.config.features.backend == 'learned'
        records = result.reports['synthetic_lidar'].records
        assert len(records) == 1 and records[0].T_target_source is not None
        assert not records[0].reason.startswith('error')
    assert report.datasets[0].pairs[0].name == 'lidar-s1000-v0'
    # The pair files were temporary.
    assert not report.datasets[0].pairs[0].source.exists()


# -- data -----------------------------------------------------------------------------------------
@needs_data
def test_default_data_is_the_3dmatch_pairs_of_the_shared_manifest(monkeypatch):
    monkeypatch.chdir(REPO)
    data = ablation.manifest_data()
    names = [p.name for p in data.pairs]
    assert names == ['3dmatch-geotransformer-demo', '3dlomatch-redkitchen-34-to-21']
    dd = ablation.manifest_data(target_voxel=0.1)
    assert dd.target_voxel == 0.1 and '3DMatch-DD target voxel 0.1 m' in dd.title


def test_synthetic_data_skips_seeds_without_a_pair(tmp_path, small_pair):
    from cross_pcr_ros.core.errors import CrossPCRError

    def make(sensor, seed):
        if seed == 1001:
            raise CrossPCRError('no well-posed view')
        return small_pair

    data = ablation.synthetic_data('synthetic_lidar', [1000, 1001], tmp_path, make_pair=make)
    assert [p.name for p in data.pairs] == ['lidar-s1000-v0']
    assert data.skipped == ('seed 1001: no well-posed view',)
    np.testing.assert_array_equal(np.load(data.pairs[0].source), small_pair.source)


# -- the command line -----------------------------------------------------------------------------
def _run(capsys, *argv):
    code = cli.main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def test_cli_options(capsys, manifest, monkeypatch, tmp_path):
    FakeRegistrar.made = []
    monkeypatch.setattr(cross_pcr_ros.core, 'Registrar', FakeRegistrar)
    out_json = tmp_path / 'ablation.json'
    code, out, err = _run(capsys, 'evaluate', manifest, '--ablation', '--ablation-rows',
                          'loose,stage', '--set', 'seed=2', '-o', out_json)
    assert code == 0, err
    assert 'w/o loose generation' in out and 'one-stage matching' in out
    assert 'strict selection' not in out and 'encoder' not in out
    doc = json.loads(out_json.read_text())
    assert [r['key'] for r in doc['rows']] == ['one_to_one', 'loose_generation', 'one_stage',
                                               'two_stage']
    assert all(c.seed == 2 for c in FakeRegistrar.made) and len(FakeRegistrar.made) == 3
    for argv, match in [
        (['--ablation', '--ablation-checkpoint', 'pointnet=x.pt'], 'unknown name'),
        (['--ablation', '--ablation-checkpoint', 'dre'], 'NAME=PATH'),
        (['--ablation', '--ablation-rows', 'nope'], 'nope'),
        (['--ablation', '--ablation-data', 'kitti'], 'kitti'),
        (['--ablation', '--ablation-seeds', 'x'], 'seeds'),
        (['--ablation', '--baseline', 'fgr'], '--baseline'),
        (['--ablation-checkpoint', 'dre=x.pt'], 'needs --ablation'),
    ]:
        code, _, err = _run(capsys, 'evaluate', manifest, *argv)
        assert code == 2 and match in err.strip().splitlines()[-1], (argv, err)
    code, _, err = _run(capsys, 'evaluate')
    assert code == 2 and 'MANIFEST' in err


@needs_data
def test_cli_ablation_on_a_real_pair(capsys, tmp_path):
    entry = json.loads((DATA / 'manifest.json').read_text())[0]
    one = dict(entry, source=str(DATA / entry['source']), target=str(DATA / entry['target']))
    manifest = tmp_path / 'one.json'
    manifest.write_text(json.dumps([one]))
    out_json = tmp_path / 'ablation.json'
    code, out, err = _run(capsys, 'evaluate', manifest, '--ablation', '--output', out_json)
    assert code == 0, err
    assert 'Ablation (paper Table 6) on pairs of one.json (1 pairs)' in out
    rows = [line for line in out.splitlines() if line[:1].isdigit()]
    assert len(rows) == 8
    for line, label in zip(rows, LABELS):
        assert label in line
    assert 'skipped: no checkpoint' in rows[0] and 'skipped: no checkpoint' in rows[1]
    doc = json.loads(out_json.read_text())
    ran = [r for r in doc['rows'] if r['status'] == 'ran']
    assert [r['key'] for r in ran] == ['one_to_one', 'loose_generation', 'no_strict_selection',
                                       'one_stage']
    for row in ran:
        record = row['results']['manifest']['pairs'][0]
        assert record['method'] == 'cross_pcr' and record['time_s'] > 0
    # The full method registers this easy pair.
    assert doc['rows'][3]['results']['manifest']['pairs'][0]['success'] is True


def test_paths_are_shown_relative_only_under_the_working_folder(tmp_path, monkeypatch):
    from cross_pcr_ros.evaluation import ablation

    monkeypatch.chdir(tmp_path)
    assert ablation._display(tmp_path / 'runs' / 'dre.pt') == str(Path('runs') / 'dre.pt')
    assert ablation._display(Path('/nope.pt')) == '/nope.pt'   # not ../../nope.pt
