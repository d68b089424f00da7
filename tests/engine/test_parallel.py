"""The kernels on several threads: the same bits as on one, and no thread left behind."""

import os
import threading
import time

import numpy as np
import pytest

from vblend_addon import parallel
from vblend_addon.dual_quaternion import DualQuaternionPlan
from vblend_addon.influences import Influences
from vblend_addon.skinning import LinearBlendPlan

VERTICES = 70_000  # several chunks, and a short last one
BONES = 48


def _influences(kind: str, rng: np.random.Generator) -> Influences:
    if kind in ("sorted", "shuffled"):
        base = (np.arange(VERTICES) * BONES // VERTICES).clip(0, BONES - 4)
        idx = base[:, None] + np.arange(4)  # long runs of one combination: the grouped paths
        if kind == "shuffled":
            idx = idx[rng.permutation(VERTICES)]  # the linear plan permutes
    else:
        idx = np.argsort(rng.random((VERTICES, BONES)), axis=1)[:, :4]
    weights = rng.random((VERTICES, 4)).astype(np.float32)
    weights[rng.random(VERTICES) < 0.01] = 0  # some vertices Blender leaves alone
    return Influences(bone_indices=idx.astype(np.int32), weights=weights)


def _pose(rng: np.random.Generator) -> np.ndarray:
    """(B, 4, 4) float64 rigid transforms, some more than 90 degrees apart (sign flips)."""
    angles = rng.uniform(-3.0, 3.0, BONES)
    axes = rng.normal(size=(BONES, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    x, y, z = axes.T
    c, s = np.cos(angles), np.sin(angles)
    t = 1 - c
    m = np.tile(np.eye(4), (BONES, 1, 1))
    m[:, 0, :3] = np.stack([t * x * x + c, t * x * y - s * z, t * x * z + s * y], axis=1)
    m[:, 1, :3] = np.stack([t * x * y + s * z, t * y * y + c, t * y * z - s * x], axis=1)
    m[:, 2, :3] = np.stack([t * x * z - s * y, t * y * z + s * x, t * z * z + c], axis=1)
    m[:, :3, 3] = rng.normal(size=(BONES, 3))
    return m


@pytest.mark.parametrize("kind", ["sorted", "shuffled", "incoherent"])
@pytest.mark.parametrize("method", ["linear", "dual_quaternion"])
def test_results_do_not_depend_on_thread_count(monkeypatch, kind, method):
    rng = np.random.default_rng(7)
    influences = _influences(kind, rng)
    positions = rng.normal(size=(VERTICES, 3)).astype(np.float32)
    pose = _pose(rng)
    mask = rng.random(VERTICES).astype(np.float32)
    plan_type = LinearBlendPlan if method == "linear" else DualQuaternionPlan
    results = []
    for threads in ("1", "2", "5"):
        monkeypatch.setenv(parallel.THREADS_VARIABLE, threads)
        plan = plan_type(influences, BONES, mask)
        results.append(plan.deform(positions, pose))
    assert parallel.thread_count() == 5
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])  # bit for bit


@pytest.mark.parametrize("kind", ["sorted", "shuffled", "incoherent"])
def test_frame_blocks_do_not_depend_on_thread_count(monkeypatch, kind):
    rng = np.random.default_rng(8)
    influences = _influences(kind, rng)
    positions = rng.normal(size=(VERTICES, 3)).astype(np.float32)
    poses = np.stack([_pose(rng) for _ in range(10)])
    results = []
    for threads in ("1", "2", "5"):
        monkeypatch.setenv(parallel.THREADS_VARIABLE, threads)
        results.append(LinearBlendPlan(influences, BONES).deform_frames(positions, poses))
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])  # bit for bit


def test_no_thread_outlives_the_kernel(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "4")
    rng = np.random.default_rng(1)
    plan = LinearBlendPlan(_influences("incoherent", rng), BONES)
    before = {t.ident for t in threading.enumerate()}
    plan.deform(rng.normal(size=(VERTICES, 3)).astype(np.float32), _pose(rng))
    assert {t.ident for t in threading.enumerate()} == before


def test_a_chunk_error_propagates(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")

    def work(index, start, end):
        if index == 2:
            raise ValueError("chunk 2")

    with pytest.raises(ValueError, match="chunk 2"):
        parallel.run_chunks(work, 100, 10)


@pytest.mark.parametrize(
    ("value", "expected"),
    [("3", 3), ("0", 1), ("-2", 1), ("many", 1), (" 2 ", 2), ("1.5", 1), ("+2", 1), ("1_0", 1), ("\u0663", 1), ("", None)],
)
def test_thread_count_override(monkeypatch, value, expected):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, value)
    assert parallel.thread_count() == (expected or max(1, os.cpu_count() or 1))
    # Every value the count falls back on is one the command line refuses, by name.
    problem = parallel.thread_setting_problem()
    if expected == 1 and value.strip() != "1":
        assert problem is not None and parallel.THREADS_VARIABLE in problem and repr(value.strip()) in problem
    else:
        assert problem is None


def test_thread_count_defaults_to_the_cores(monkeypatch):
    monkeypatch.delenv(parallel.THREADS_VARIABLE, raising=False)
    assert parallel.thread_count() == max(1, os.cpu_count() or 1)


def test_max_threads_one_runs_on_the_calling_thread(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "4")
    seen = set()
    parallel.run_chunks(lambda index, start, end: seen.add(threading.get_ident()), 100, 10, max_threads=1)
    assert seen == {threading.get_ident()}
    seen.clear()

    meet = threading.Barrier(2, timeout=60)  # each worker's first chunk waits for the other: no timing

    def both(index, start, end):
        if threading.get_ident() not in seen:
            seen.add(threading.get_ident())
            meet.wait()

    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    parallel.run_chunks(both, 100, 10)
    assert len(seen) == 2  # the calling thread and the helper started for the call


@pytest.mark.parametrize("threads", ["1", "2"])
def test_a_set_stop_event_stops_run_chunks_before_its_next_chunk(monkeypatch, threads):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, threads)
    stop = threading.Event()
    ran = []

    def work(index, start, end):
        ran.append(index)
        if index == 2:
            stop.set()

    with parallel.stoppable(stop), pytest.raises(parallel.Stopped):
        parallel.run_chunks(work, 1000, 10)
    # Chunks already started finish; no chunk starts after the stop (100 in all).
    assert ran[:3] == [0, 1, 2] if threads == "1" else 2 in ran
    assert len(ran) == 3 if threads == "1" else len(ran) < 100


def test_stop_points_are_free_outside_stoppable_and_after_it():
    stop = threading.Event()
    stop.set()
    parallel.stop_point()  # no stoppable block: nothing to stop
    with parallel.stoppable(stop), pytest.raises(parallel.Stopped):
        parallel.stop_point()
    parallel.stop_point()  # the block has ended
    ran = []
    with parallel.stoppable(threading.Event()):
        parallel.run_chunks(lambda i, s, e: ran.append(i), 30, 10)
    assert sorted(ran) == [0, 1, 2]


def test_blas_threads_sets_numpys_openblas_for_the_block_and_puts_it_back():
    functions = parallel._openblas_thread_functions()
    if not functions:
        pytest.skip("numpy's BLAS is not an OpenBLAS found in /proc/self/maps here")
    get = functions[0][0]
    before = get()
    with pytest.raises(ValueError), parallel.blas_threads(1):
        assert get() == 1
        np.ones((64, 64)) @ np.ones((64, 64))  # BLAS still works on one thread
        raise ValueError("unwinds")
    assert get() == before
    with parallel.blas_threads(before + 3):  # never raises the count
        assert get() == before


def test_blas_threads_is_a_no_op_without_openblas(monkeypatch):
    monkeypatch.setattr(parallel, "_openblas_thread_functions", lambda: ())
    with parallel.blas_threads(1):
        pass


def test_openblas_paths_keep_spaces_and_skip_other_lines():
    maps = [
        "7f0000000000-7f0000001000 r-xp 00000000 fd:01 123 /opt/My Programs/numpy.libs/libopenblas64_p-r0.so\n",
        "7f0000001000-7f0000002000 r--p 00001000 fd:01 123 /opt/My Programs/numpy.libs/libopenblas64_p-r0.so\n",
        "7f0000002000-7f0000003000 rw-p 00000000 00:00 0 \n",
        "7f0000003000-7f0000004000 r-xp 00000000 fd:01 9 /usr/lib/libc.so.6\n",
        "7f0000004000-7f0000005000 r-xp 00000000 fd:01 7 /tmp/libscipy_openblas64_-abc.so\n",
    ]
    assert parallel._openblas_paths(maps) == [
        "/opt/My Programs/numpy.libs/libopenblas64_p-r0.so",
        "/tmp/libscipy_openblas64_-abc.so",
    ]


@pytest.mark.parametrize("kind", ["sorted", "shuffled"])
def test_grouped_linear_chunks_on_every_core_give_the_same_bits(monkeypatch, kind):
    # Large meshes run grouped single-frame chunks on every core; force that path at this size.
    from vblend_addon import skinning

    monkeypatch.setattr(skinning, "_GROUPED_THREADS_FROM", 0)
    rng = np.random.default_rng(9)
    influences = _influences(kind, rng)
    positions = rng.normal(size=(VERTICES, 3)).astype(np.float32)
    pose = _pose(rng)
    results = []
    for threads in ("1", "2", "5"):
        monkeypatch.setenv(parallel.THREADS_VARIABLE, threads)
        plan = LinearBlendPlan(influences, BONES)
        assert plan._grouped
        results.append(plan.deform(positions, pose))
    for other in results[1:]:
        np.testing.assert_array_equal(other, results[0])


def test_each_worker_knows_its_index_and_the_caller_is_worker_0(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "3")
    seen = {}
    caller_ran = threading.Event()  # the helpers wait for the caller's first chunk: a late caller still takes one

    def work(index, start, end):
        if parallel.worker_index() == 0:
            caller_ran.set()
        else:
            assert caller_ran.wait(60)
        seen.setdefault(threading.get_ident(), set()).add(parallel.worker_index())

    parallel.run_chunks(work, 60, 2)
    assert all(len(indices) == 1 for indices in seen.values())  # one index per thread
    assert seen[threading.get_ident()] == {0}
    assert {i for indices in seen.values() for i in indices} <= {0, 1, 2}
    assert parallel.worker_index() == 0  # and 0 again outside


def test_a_helper_error_stops_the_others_and_reaches_the_caller(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    ran = []
    before = {t.ident for t in threading.enumerate()}

    failed = threading.Event()
    after = []

    def work(index, start, end):
        if failed.is_set():
            after.append(index)
        ran.append(index)
        time.sleep(0.001)
        if parallel.worker_index() == 1:
            failed.set()
            raise KeyError("helper")

    with pytest.raises(KeyError, match="helper"):
        parallel.run_chunks(work, 10_000, 1)
    # Counted from the failure, not from the start: a late helper thread does not matter. The caller
    # may take chunks while the failing helper waits to be scheduled and report; never all.
    assert len(ran) < 10_000 and len(after) < 2_000  # not stopping runs all 10,000
    assert {t.ident for t in threading.enumerate()} == before


def test_scratch_keeps_each_workers_arrays_between_calls_and_never_shares_a_busy_set(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    scratch = parallel.Scratch()
    with scratch.borrowed() as mine:
        assert mine is scratch
        first = mine.array("rows", (3, 100), np.float64)
        with scratch.borrowed() as other:  # the set is busy: a throwaway one
            assert other is not scratch
            assert not np.shares_memory(other.array("rows", (3, 100), np.float64), first)
    with scratch.borrowed() as again:
        kept = again.array("rows", (2, 50), np.float64)  # smaller: the same memory
        assert np.shares_memory(kept, first) and kept.flags.c_contiguous and kept.shape == (2, 50)
        assert again.array("rows", (3, 100), np.float32).dtype == np.float32  # another dtype: new
    seen = {}
    meet = threading.Barrier(2, timeout=60)  # each worker's first chunk waits for the other: no timing

    def work(index, start, end):
        first = parallel.worker_index() not in seen
        seen[parallel.worker_index()] = scratch.array("chunk", (end - start,), np.float64)
        if first:
            meet.wait()

    parallel.run_chunks(work, 40, 10)
    assert len(seen) == 2 and not np.shares_memory(seen[0], seen[1])  # per worker
    assert scratch.nbytes == sum(a.nbytes for a in scratch._arrays.values())


def test_a_helper_that_cannot_start_leaves_the_chunks_to_the_others(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "3")
    start = threading.Thread.start
    started = []

    def second_fails(thread):
        if thread.name.startswith("vblend-kernel"):
            started.append(thread.name)
            if len(started) == 2:
                raise RuntimeError("can't start new thread")
        start(thread)

    monkeypatch.setattr(threading.Thread, "start", second_fails)
    done = []
    before = {t.ident for t in threading.enumerate()}
    parallel.run_chunks(lambda index, s, e: (time.sleep(0.001), done.append(index)), 40, 1)
    assert sorted(done) == list(range(40))
    assert {t.ident for t in threading.enumerate()} == before


def test_run_chunks_nested_in_a_worker_runs_there_with_that_workers_index(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    inner = {}

    def outer(index, start, end):
        me = (threading.get_ident(), parallel.worker_index())
        seen = set()
        parallel.run_chunks(lambda i, s, e: seen.add((threading.get_ident(), parallel.worker_index())), 10, 1)
        inner[index] = (me, seen)
        time.sleep(0.002)

    parallel.run_chunks(outer, 8, 1)
    assert all(seen == {me} for me, seen in inner.values())


# --- Background: a frame loop's kernel work beside Blender's frame evaluation ---


def test_background_runs_one_job_at_a_time_in_order_beside_the_caller(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    log = []
    release = threading.Event()

    def job(name, wait):
        if wait:
            assert release.wait(5)
        log.append((name, threading.current_thread().name))

    before = {t.ident for t in threading.enumerate()}
    with parallel.Background() as background:
        background.run(job, "first", True)
        log.append(("caller", threading.current_thread().name))  # goes on while the job waits
        release.set()
        background.run(job, "second", False)  # waits for the first before starting
    assert [entry[0] for entry in log] == ["caller", "first", "second"]
    assert log[1][1] == log[2][1] == "vblend-background"
    assert {t.ident for t in threading.enumerate()} == before  # waited for on leaving the block


def test_background_raises_a_jobs_error_at_the_next_run_wait_or_exit(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")

    def fail(message):
        raise ValueError(message)

    ran = []
    with parallel.Background() as background:
        background.run(fail, "block 1")
        with pytest.raises(ValueError, match="block 1"):
            background.run(ran.append, "never")
        assert ran == []  # the failed job's successor did not start
        background.run(fail, "block 2")
        with pytest.raises(ValueError, match="block 2"):
            background.wait()
        background.wait()  # reported once
    with pytest.raises(ValueError, match="block 3"), parallel.Background() as background:
        background.run(fail, "block 3")


@pytest.mark.parametrize("threads", ["1", "2"])
def test_background_reports_the_earlier_error_whatever_the_thread_count(monkeypatch, threads):
    # The job (block k's compare) started before the loop failed (reading a frame of block k + 1):
    # its error is the one raised, as when the job ran in the caller.
    monkeypatch.setenv(parallel.THREADS_VARIABLE, threads)
    finished = []

    def slow_failure():
        time.sleep(0.05)
        finished.append(True)
        raise ValueError("block k")

    before = {t.ident for t in threading.enumerate()}
    with pytest.raises(ValueError, match="block k"), parallel.Background() as background:
        background.run(slow_failure)
        raise KeyError("frame of block k + 1")
    assert finished == [True]
    assert {t.ident for t in threading.enumerate()} == before
    with pytest.raises(KeyError), parallel.Background() as background:  # a job that succeeded
        background.run(finished.append, True)
        raise KeyError("loop")


def test_background_waits_and_drops_the_jobs_error_when_the_block_is_cancelled(monkeypatch):
    # A cancel (GeneratorExit at a frame loop's yield) or an interrupt wins over the job's own error.
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    finished = []

    def slow_failure():
        time.sleep(0.05)
        finished.append(True)
        raise ValueError("job")

    before = {t.ident for t in threading.enumerate()}
    with pytest.raises(KeyboardInterrupt), parallel.Background() as background:
        background.run(slow_failure)
        raise KeyboardInterrupt
    assert finished == [True]
    assert {t.ident for t in threading.enumerate()} == before

    def frames(background):
        with background:
            background.run(slow_failure)
            yield

    steps = frames(parallel.Background())
    next(steps)
    steps.close()  # GeneratorExit at the yield: the job is joined, its error dropped
    assert finished == [True, True]


def test_background_on_one_thread_runs_each_job_in_the_caller_at_once(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "1")
    names = []
    with parallel.Background() as background:
        background.run(lambda: names.append(threading.current_thread().name))
        assert names == [threading.current_thread().name]
        with pytest.raises(ValueError, match="now"):
            background.run(lambda: (_ for _ in ()).throw(ValueError("now")))


def test_background_jobs_see_the_callers_stop_event_and_may_use_run_chunks(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    event = threading.Event()
    chunks = []

    def job():
        parallel.run_chunks(lambda index, s, e: chunks.append(index), 8, 2)
        event.set()
        parallel.stop_point()

    with parallel.stoppable(event), parallel.Background() as background:
        background.run(job)
        with pytest.raises(parallel.Stopped):
            background.wait()
    assert sorted(chunks) == [0, 1, 2, 3]


def test_background_job_that_cannot_start_a_thread_runs_in_the_caller(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")

    def refuse(thread):
        raise RuntimeError("can't start new thread")

    monkeypatch.setattr(threading.Thread, "start", refuse)
    names = []
    with parallel.Background() as background:
        background.run(lambda: names.append(threading.current_thread().name))
    assert names == [threading.current_thread().name]


def test_background_keeps_its_thread_when_an_interrupt_stops_the_wait(monkeypatch):
    # Ctrl+C inside join(): the thread must still be joined on leaving the block, not forgotten.
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    release = threading.Event()
    done = []
    real_join = threading.Thread.join
    interrupted = []

    def join_once_interrupted(thread, timeout=None):
        if thread.name == "vblend-background" and not interrupted:
            interrupted.append(True)
            release.set()
            raise KeyboardInterrupt
        return real_join(thread, timeout)

    def job():
        assert release.wait(5)
        time.sleep(0.05)
        done.append("job")

    monkeypatch.setattr(threading.Thread, "join", join_once_interrupted)
    before = {t.ident for t in threading.enumerate()}
    with pytest.raises(KeyboardInterrupt), parallel.Background() as background:
        background.run(job)
        background.wait()
    assert done == ["job"]  # finished before the block was left
    assert {t.ident for t in threading.enumerate()} == before


def test_background_refuses_run_and_wait_from_its_own_job(monkeypatch):
    monkeypatch.setenv(parallel.THREADS_VARIABLE, "2")
    with parallel.Background() as background:

        def nested():
            background.run(lambda: None)

        background.run(nested)
        with pytest.raises(RuntimeError, match="from its own job"):
            background.wait()
        background.run(background.wait)
        with pytest.raises(RuntimeError, match="from its own job"):
            background.wait()
    assert all(t.name != "vblend-background" for t in threading.enumerate())
