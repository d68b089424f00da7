"""Progress and Esc on every long operation: Verify, Limit Influences, Build Palette and the panel's Refresh.

Each operator runs a StepJob (operators/jobs.py), modal from the UI (a few
steps per timer event, Esc cancels) and synchronous headless. Headless there
are no events, so these tests drive the job object the operator's modal()
steps, as the bake's test does: after any number of steps, a cancel leaves
the saved file bit-identical to one saved before, and a job run to its end
gives what the synchronous call gives.
"""

import hashlib
import json
import re

import bpy
import pytest
from scene_tools import make_active, snapshot

TUBE_RIG = {"bone_count": 4, "max_influences": 4}
FRAMES = list(range(1, 9))


def saved_bytes(tmp_path, name: str) -> str | None:
    """The sha256 of the open file saved uncompressed as a copy, twice (the session's file stays as it was).

    None before Blender 5.0, where `snapshot` alone compares: 4.2 and 4.5 write
    memory addresses into the file (on 4.2 two saves of one state differ, on
    4.5 an array Blender re-allocated while reading changes them; measured),
    5.0 writes the same bytes for the same data.
    """
    if bpy.app.version < (5, 0):
        return None
    digests = set()
    for attempt in (1, 2):
        path = tmp_path / f"{name}{attempt}.blend"
        bpy.ops.wm.save_as_mainfile(filepath=str(path), copy=True, compress=False)
        digests.add(hashlib.sha256(path.read_bytes()).hexdigest())
    assert len(digests) == 1, "two saves of one state differ"
    return digests.pop()


def assert_same_file(tmp_path, before: str | None) -> None:
    if before is not None:
        assert saved_bytes(tmp_path, "after") == before


# The values each verb's job runs with: what the operator's properties would be.
FRAME_VALUES = {"use_action_range": False, "frame_start": FRAMES[0], "frame_end": FRAMES[-1], "frame_step": 1}
VALUES = {
    "verify": FRAME_VALUES,
    "limit_influences": {**FRAME_VALUES, "max_influences": 2, "method": "OPTIMAL", "quantize": "NONE", "compare_methods": True},
    "build_palette": {"profile": "CUSTOM", "palette_size": 3, "max_influences": 4, "fit_faces": True, "show_colors": True},
    "refresh_facts": {},
}


def verb_job(vb, obj, scene, verb):
    """The job the operator runs: the verb's, from the registry (operators/verbs/registry.py)."""
    verbs = vb.operators.verbs.registry
    entry = verbs.VERBS[verb]
    return entry.job(obj, scene, verbs.operator_values(entry, **VALUES[verb]))


def jobs(vb, obj, scene):
    """verb -> a function making the job the operator runs, on the tube."""
    return {
        "verify": lambda: verb_job(vb, obj, scene, "verify"),
        "limit_influences": lambda: verb_job(vb, obj, scene, "limit_influences"),
        "build_palette": lambda: verb_job(vb, obj, scene, "build_palette"),
        "refresh_facts": lambda: verb_job(vb, obj, scene, "refresh_facts"),
    }


def result_dict(verb, result):
    """What a job's result says, comparable between two runs (times aside): the plan's report, or the report."""
    if verb == "verify":
        return getattr(result, "report", result).to_dict()
    if verb == "limit_influences":
        return json.loads(json.dumps(getattr(result, "capping", result).report))
    if verb == "build_palette":
        return json.loads(json.dumps(getattr(result, "palette", result).report))
    return getattr(result, "facts", result)


VERBS = ["verify", "limit_influences", "build_palette", "refresh_facts"]


@pytest.fixture
def rig(vb, tube):
    obj, _arm = tube
    make_active(obj)
    scene = bpy.context.scene
    scene.frame_set(7, subframe=0.25)
    return obj, scene


@pytest.mark.parametrize("verb", VERBS)
def test_the_job_steps_to_its_total_and_gives_what_the_synchronous_call_gives(vb, rig, verb):
    obj, scene = rig
    job = jobs(vb, obj, scene)[verb]()
    seen = []
    result = job.run(seen.append)
    assert job.finished and job.done == job.total
    assert seen == list(range(1, job.total))  # the bar moves one step at a time to the end, never past it
    run_steps = vb.operators.jobs.run_steps
    synchronous = {
        "verify": lambda: vb.operators.verbs.verify.verify_object(obj, scene, FRAMES),
        "limit_influences": lambda: run_steps(vb.operators.verbs.influences.capping_steps(
            obj, scene, 2, "OPTIMAL", "NONE", FRAMES, "DROP_LOWEST"
        )),
        "build_palette": lambda: run_steps(vb.operators.verbs.palette.palette_steps(
            obj, scene, vb.operators.verbs.palette.resolve_profile("CUSTOM", 3, 4), fit_faces=True, show_colors=True
        )),
        "refresh_facts": lambda: vb.operators.ui.panels.compute_facts(obj, scene),
    }[verb]()
    assert result_dict(verb, result) == result_dict(verb, synchronous)


@pytest.mark.parametrize("verb", VERBS)
@pytest.mark.parametrize("where", ["before_the_first_step", "after_one_step", "midway", "before_the_last_step"])
def test_cancel_leaves_the_file_bit_identical(vb, rig, tmp_path, verb, where):
    obj, scene = rig
    before, before_file = snapshot(vb, obj), saved_bytes(tmp_path, "before")
    job = jobs(vb, obj, scene)[verb]()
    steps = {"before_the_first_step": 0, "after_one_step": 1, "midway": job.total // 2, "before_the_last_step": job.total - 1}
    for _ in range(steps[where]):
        assert not job.step()
    assert job.done == steps[where]
    job.cancel()
    assert not job.finished and job.cancelled
    assert (scene.frame_current, scene.frame_subframe) == (7, 0.25)
    assert snapshot(vb, obj) == before
    assert_same_file(tmp_path, before_file)
    job.cancel()  # a second cancel does nothing
    with pytest.raises(RuntimeError, match="cancelled"):
        job.step()
    # The operator still works afterwards.
    assert getattr(bpy.ops.vblend, verb)() == {"FINISHED"}


@pytest.mark.parametrize("verb", VERBS)
def test_headless_a_long_job_says_how_far_it_is_on_stderr(vb, rig, verb, monkeypatch, capsys):
    # blender -b shows no progress bar: past HEADLESS_PROGRESS_SECONDS (here 0) each step says how far it is.
    obj, scene = rig
    label = {"verify": "Verify", "limit_influences": "Limit Influences", "build_palette": "Build Palette"}.get(verb, "Refresh")
    job = jobs(vb, obj, scene)[verb]()
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 0.0)
    job.run()
    lines = capsys.readouterr().err.splitlines()
    pattern = re.escape(f"vblend: {label} '{obj.name}': ") + r"(\d+) of (\d+) steps \((\d+)%\), \d+ s"
    said = [re.fullmatch(pattern, line) for line in lines]
    assert said and all(said), lines
    assert [int(m.group(1)) for m in said] == list(range(1, job.total))
    assert {int(m.group(2)) for m in said} == {job.total}
    # Within the interval (the default 10 s) nothing is said.
    monkeypatch.setattr(vb.operators.jobs, "HEADLESS_PROGRESS_SECONDS", 3600.0)
    jobs(vb, obj, scene)[verb]().run()
    assert capsys.readouterr().err == ""


def test_verify_steps_frame_by_frame(vb, rig):
    # One step per frame: Esc is answered between two frames, whatever the mesh's size.
    obj, scene = rig
    job = verb_job(vb, obj, scene, "verify")
    assert job.total == len(FRAMES) + 1  # and the report
    for k in range(1, len(FRAMES) + 1):
        assert not job.step() and job.done == k
    assert job.step() and job.result.report.passed


def test_an_error_during_the_job_unwinds_it(vb, rig, tmp_path, monkeypatch):
    obj, scene = rig
    before, before_file = snapshot(vb, obj), saved_bytes(tmp_path, "before")
    job = verb_job(vb, obj, scene, "verify")
    assert not job.step()

    class Fault(Exception):
        pass

    def failing(*_args, **_kwargs):
        raise Fault("injected")

    monkeypatch.setattr(vb.operators.bridge, "read_evaluated_positions", failing)
    with pytest.raises(Fault):
        job.step()
    monkeypatch.undo()
    assert (scene.frame_current, scene.frame_subframe) == (7, 0.25)
    assert snapshot(vb, obj) == before
    assert_same_file(tmp_path, before_file)


@pytest.mark.parametrize("verb", VERBS)
def test_invoke_without_a_window_runs_synchronously(vb, rig, verb):
    assert bpy.app.background  # no events, no timers: the modal path cannot run
    assert getattr(bpy.ops.vblend, verb)("INVOKE_DEFAULT") == {"FINISHED"}


@pytest.mark.parametrize("verb", VERBS)
def test_every_long_operator_has_the_modal_path(vb, verb):
    cls = getattr(bpy.types, f"VBLEND_OT_{verb}")
    assert issubclass(cls, vb.operators.jobs.ModalJobOperator)
    for method in ("invoke", "modal", "cancel", "execute"):
        assert getattr(cls, method) is getattr(vb.operators.jobs.ModalJobOperator, method)


# The modal path runs the engine's long work (capping, partition, draw-call counts) on a worker thread.


@pytest.mark.parametrize("verb", VERBS)
def test_threaded_the_job_gives_the_same_result(vb, rig, verb):
    obj, scene = rig
    synchronous = jobs(vb, obj, scene)[verb]().run()
    job = jobs(vb, obj, scene)[verb]()
    job.threaded = True
    threads = set()
    while not job.step():
        if job._worker is not None:
            threads.add(job._worker.ident)  # started, on a thread of its own
        while job.waiting:  # the UI's timer events come back meanwhile
            job._worker.join(0.001)
    assert None not in threads
    assert bool(threads) == (verb != "verify")  # verify has no engine-only step: it compares Blender's frames
    assert result_dict(verb, job.result) == result_dict(verb, synchronous)


@pytest.mark.parametrize(
    ("verb", "module", "engine_function"),
    [
        ("limit_influences", "verbs.influences", "cap_influences"),
        ("build_palette", "verbs.palette", "partition_palette"),
        ("refresh_facts", "ui.panels", "subsets_per_profile"),
    ],
)
def test_esc_while_the_worker_runs_stops_it_and_unwinds(vb, rig, tmp_path, monkeypatch, verb, module, engine_function):
    import threading

    obj, scene = rig
    before, before_file = snapshot(vb, obj), saved_bytes(tmp_path, "before")
    release = threading.Event()
    layer, name = module.split(".")
    module = getattr(getattr(vb.operators, layer), name)
    original = getattr(module, engine_function)

    def held(*args, **kwargs):
        # Long engine work: it checks for a stop between chunks, as run_chunks and the partition do.
        while not release.wait(0.005):
            vb.vblend_addon.parallel.stop_point()
        return original(*args, **kwargs)

    monkeypatch.setattr(module, engine_function, held)
    job = jobs(vb, obj, scene)[verb]()
    job.threaded = True
    while not job.waiting:
        assert not job.step()
    worker = job._worker
    job.cancel()  # Esc: the work stops at its next check, the worker ends, then the scene is put back
    assert not worker.is_alive()  # no thread left running once the operator has returned
    assert not release.is_set()  # it stopped, it was not let through
    assert (scene.frame_current, scene.frame_subframe) == (7, 0.25)
    assert snapshot(vb, obj) == before
    assert_same_file(tmp_path, before_file)
    with pytest.raises(RuntimeError, match="cancelled"):
        job.step()
