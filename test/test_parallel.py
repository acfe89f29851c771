"""The shared thread pool: order, errors, nesting, its setting; results independent of it."""

import threading

import numpy as np
import pytest

from cross_pcr_ros.core import parallel
from cross_pcr_ros.core.errors import ConfigError
from cross_pcr_ros.core.features import fpfh
from cross_pcr_ros.core.pointcloud import estimate_normals


def test_results_come_in_input_order_from_several_threads(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '3')
    names = set()

    def work(i):
        names.add(threading.current_thread().name)
        return i * i
    assert parallel.thread_map(work, range(50)) == [i * i for i in range(50)]
    assert all(name.startswith('cross_pcr') for name in names)


def test_one_thread_runs_on_the_caller(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '1')
    assert set(parallel.thread_map(lambda _: threading.current_thread().name, range(5))) == \
        {threading.current_thread().name}


def test_the_first_failing_item_raises(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '2')

    def work(i):
        if i in (3, 7):
            raise ValueError(f'item {i}')
        return i
    with pytest.raises(ValueError, match='item 3'):
        parallel.thread_map(work, range(10))


def test_a_failing_map_returns_only_after_every_item_has_ended(monkeypatch):
    """No work of a failed call runs on after it (it would compete with the caller's next
    call): the items still running when one fails finish before the error is raised."""
    import time
    monkeypatch.setenv('CROSS_PCR_THREADS', '3')
    ended = []

    def work(i):
        if i == 0:
            raise ValueError('first item')
        time.sleep(0.05)
        ended.append(i)
    with pytest.raises(ValueError, match='first item'):
        parallel.thread_map(work, range(6))
    assert sorted(ended) == [1, 2, 3, 4, 5]


def test_nested_maps_run_inline_instead_of_deadlocking(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '2')
    inner = lambda i: parallel.thread_map(lambda j: (i, j), range(3))  # noqa: E731
    assert parallel.thread_map(inner, range(4)) == [[(i, j) for j in range(3)]
                                                    for i in range(4)]


@pytest.mark.parametrize('value', ['0', '-2', 'many'])
def test_a_bad_setting_is_a_config_error(monkeypatch, value):
    monkeypatch.setenv('CROSS_PCR_THREADS', value)
    with pytest.raises(ConfigError, match='CROSS_PCR_THREADS'):
        parallel.max_threads()


def test_default_uses_the_cpus_up_to_the_cap(monkeypatch):
    monkeypatch.delenv('CROSS_PCR_THREADS', raising=False)
    monkeypatch.setattr(parallel, '_override', None)
    for cpus, expected in ((1, 1), (3, 3), (parallel.DEFAULT_MAX_THREADS + 5,
                                            parallel.DEFAULT_MAX_THREADS)):
        monkeypatch.setattr(parallel.os, 'sched_getaffinity', lambda _pid, n=cpus: set(range(n)),
                            raising=False)
        assert parallel.max_threads() == expected


def test_descriptors_and_normals_do_not_depend_on_the_thread_count(monkeypatch):
    rng = np.random.default_rng(4)
    pts = rng.uniform(0, 3, (5000, 3)).astype(np.float32)
    pts[:, 2] = np.round(pts[:, 2])  # three planes
    results = []
    for threads in ('1', '4'):
        monkeypatch.setenv('CROSS_PCR_THREADS', threads)
        normals, variation = estimate_normals(pts, 0.2)
        results.append((normals, variation,
                        fpfh(pts.astype(np.float64), normals.astype(np.float64), radius=0.4,
                             max_neighbors=50)))
    for a, b in zip(*results):
        np.testing.assert_array_equal(a, b)


def test_set_max_threads_wins_over_the_environment_until_cleared(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '3')
    try:
        parallel.set_max_threads(1)
        assert parallel.max_threads() == 1
        assert set(parallel.thread_map(lambda _: threading.current_thread().name, range(4))) \
            == {threading.current_thread().name}
    finally:
        parallel.set_max_threads(None)
    assert parallel.max_threads() == 3
    for bad in (0, -1, 2.0, True, '2'):
        with pytest.raises(ConfigError, match='thread count'):
            parallel.set_max_threads(bad)


def test_submit_runs_beside_the_caller_and_inline_with_one_thread(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '2')
    here = threading.current_thread().name
    future = parallel.submit(lambda a, b=0: (threading.current_thread().name, a + b), 2, b=3)
    name, value = future.result()
    assert value == 5 and name.startswith('cross_pcr') and name != here
    # From inside the pool a submission runs at once on that thread: no nesting, no deadlock.
    inner = parallel.thread_map(
        lambda _: parallel.submit(lambda: threading.current_thread().name).result()
        == threading.current_thread().name, range(3))
    assert inner == [True] * 3
    monkeypatch.setenv('CROSS_PCR_THREADS', '1')
    future = parallel.submit(lambda: threading.current_thread().name)
    assert future.done() and future.result() == here


def test_a_failing_submission_raises_from_result(monkeypatch):
    def fail():
        raise ValueError('stage failed')
    for threads in ('1', '2'):
        monkeypatch.setenv('CROSS_PCR_THREADS', threads)
        future = parallel.submit(fail)
        with pytest.raises(ValueError, match='stage failed'):
            future.result()


def test_spare_threads_is_one_inside_the_pool(monkeypatch):
    monkeypatch.setenv('CROSS_PCR_THREADS', '3')
    assert parallel.spare_threads() == 3
    assert parallel.thread_map(lambda _: parallel.spare_threads(), range(4)) == [1] * 4


@pytest.mark.parametrize('mode', ['global', 'guess'])
def test_registrations_do_not_depend_on_the_thread_count(monkeypatch, mode):
    """Every stage that spreads over the pool (the guess's refinement beside the descriptors,
    the final refinement beside the ambiguity check, score and refinement batches, the
    search's turns, the dense blocks) gives the answer of the one-thread run to the bit."""
    from cross_pcr_ros.core import Registrar, RegistrarConfig
    from cross_pcr_ros.data.synthetic import make_well_posed_pair
    from cross_pcr_ros.evaluation.bench import perturbed_guess

    pair = make_well_posed_pair(2)
    config = RegistrarConfig().replace(**{'pyramid.max_dense_points': 3000})
    guess = None
    if mode == 'guess':
        config = config.replace(**{'prior.mode': 'restrict'})
        guess = perturbed_guess(pair.T_target_source, 'lidar-s2-v0')
    results = []
    for threads in ('1', '3'):
        monkeypatch.setenv('CROSS_PCR_THREADS', threads)
        registrar = Registrar(config)
        results.append(registrar.register(pair.source, pair.target,
                                          init_T_target_source=guess))
    one, three = results
    np.testing.assert_array_equal(one.T_target_source, three.T_target_source)
    assert (one.reason, one.fitness, one.num_hypotheses, one.score) == \
        (three.reason, three.fitness, three.num_hypotheses, three.score)
    np.testing.assert_array_equal(one.correspondence_set, three.correspondence_set)
    assert {k: repr(v) for k, v in one.info.items()} == {k: repr(v) for k, v in three.info.items()}
    assert ('guess_refinement' in three.timings_ms) == (mode == 'guess')


def test_one_registrar_serves_several_threads_at_once():
    # Three registrations from three threads, sharing one registrar and the threads' pool:
    # the same answers, to the bit, as one after another.
    from cross_pcr_ros.core import Registrar
    from cross_pcr_ros.data.synthetic import make_well_posed_pair

    registrar = Registrar()
    pairs = [make_well_posed_pair(seed) for seed in (1, 2, 3)]
    targets = [registrar.prepare(pair.target) for pair in pairs]

    def register(i):
        pair = pairs[i]
        down = pair.T_target_source[:3, :3].T @ np.array([0.0, 0.0, -1.0])
        return registrar.register(pair.source, targets[i], gravity_source=down)

    alone = [register(i) for i in range(3)]
    together = [None] * 3
    threads = [threading.Thread(target=lambda i=i: together.__setitem__(i, register(i)))
               for i in range(3)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    for a, b in zip(alone, together):
        assert b is not None
        np.testing.assert_array_equal(a.T_target_source, b.T_target_source)
        assert (a.accepted, a.reason, a.fitness) == (b.accepted, b.reason, b.fitness)


def test_a_forked_child_gets_a_pool_of_its_own():
    """A torch DataLoader worker is a fork of a process whose pool has run: the copy of that
    pool has no threads, and work handed to it would wait forever."""
    import os
    import signal

    parallel.set_max_threads(2)
    try:
        assert parallel.thread_map(lambda x: x + 1, range(4)) == [1, 2, 3, 4]   # pool started
        pid = os.fork()
        if pid == 0:   # the child: exit 0 only if the pool works
            code = 1
            try:
                code = 0 if parallel.thread_map(lambda x: x * 2, range(4)) == [0, 2, 4, 6] else 1
            finally:
                os._exit(code)
        for _ in range(200):   # 20 s
            done, status = os.waitpid(pid, os.WNOHANG)
            if done:
                break
            threading.Event().wait(0.1)
        else:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
            pytest.fail('the forked child hung on the pool')
        assert os.WIFEXITED(status) and os.WEXITSTATUS(status) == 0
    finally:
        parallel.set_max_threads(None)
