"""One entry point per verb (operators/verbs/registry.py): the operator, its modal job, the CLI and the demo all run
the verb's plan and apply from the registry, and the command line names no verb.
"""

import argparse
import ast
import dataclasses
import re
from pathlib import Path

import bpy
from scene_tools import make_active

OPERATORS = Path(__file__).resolve().parents[3] / "operators"
# The modules that hold verbs (operators/verbs/ after issue 28's move), the format plug-ins, the demo.
VERB_MODULES = {
    "verify", "influences", "palette", "bake", "export", "export_skinned", "export_vat", "action_clips", "selection",
    "demo", "formats",
}


def _docstrings(tree) -> set[int]:
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Module | ast.FunctionDef | ast.AsyncFunctionDef | ast.ClassDef) and node.body:
            first = node.body[0]
            if isinstance(first, ast.Expr) and isinstance(first.value, ast.Constant) and isinstance(first.value.value, str):
                found.add(id(first.value))
    return found


def _verb_names_in(path: Path, verb_words: set[str]) -> list[str]:
    """Where the code of ``path`` (not its comments or docstrings) names a verb or imports a verb module."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    docs = _docstrings(tree)
    words = re.compile(r"\b(" + "|".join(sorted(verb_words)) + r")\b")
    found = []
    for node in ast.walk(tree):
        where = f"{path.name}:{getattr(node, 'lineno', '?')}"
        if isinstance(node, ast.Constant) and isinstance(node.value, str) and id(node) not in docs:
            if words.search(node.value):
                found.append(f"{where} string {node.value[:60]!r}")
        elif isinstance(node, ast.ImportFrom):
            parts = [*(node.module or "").split("."), *(alias.name for alias in node.names)]
            if VERB_MODULES & set(parts):
                found.append(f"{where} import {parts}")
        elif isinstance(node, ast.Name) and (node.id in VERB_MODULES or node.id in verb_words):
            found.append(f"{where} name {node.id}")
        elif isinstance(node, ast.Attribute) and node.attr in VERB_MODULES:
            found.append(f"{where} attribute {node.attr}")
    return found


def test_the_command_line_names_no_verb(vb):
    verbs = vb.operators.verbs.registry
    names = set(verbs.cli_verbs()) | set(verbs.COMMANDS) | {"verify", "limit", "palette", "bake", "export", "demo"}
    files = sorted((OPERATORS / "cli").glob("*.py"))
    assert files
    found = [hit for path in files for hit in _verb_names_in(path, names)]
    assert found == [], "\n".join(found)


def test_no_twin_entry_points_remain():
    """No ``plan_X_job`` or ``X_job`` beside ``plan_X``: a verb's one entry point is its registry entry."""
    found = []
    for path in sorted(OPERATORS.rglob("*.py")):
        tree = ast.parse(path.read_text(encoding="utf-8"))
        for node in tree.body:
            if isinstance(node, ast.FunctionDef) and re.fullmatch(r"plan_\w+_job|\w+_job|plan_\w+_steps", node.name):
                found.append(f"{path.relative_to(OPERATORS)}:{node.lineno} {node.name}")
            # make_job is the modal operator's hook: only the kit (jobs) and the registry's mixin define it.
            if isinstance(node, ast.ClassDef) and path.name not in ("jobs.py", "registry.py"):
                for item in node.body:
                    if isinstance(item, ast.FunctionDef) and item.name in ("make_job", "finish"):
                        found.append(f"{path.relative_to(OPERATORS)}:{item.lineno} {node.name}.{item.name}")
    assert found == [], "\n".join(found)


def test_every_verb_of_the_command_line_is_one_object(vb, tube):
    obj, _arm = tube
    make_active(obj)
    verbs, jobs = vb.operators.verbs.registry, vb.operators.jobs
    changing = {name for name, verb in verbs.cli_verbs().items() if verb.changes_file}
    assert changing == {"limit", "palette", "bake"}
    assert {name for name, verb in verbs.cli_verbs().items() if verb.outputs} == {"export"}
    for name in ("verify", "limit", "palette", "bake"):
        verb = verbs.cli_verbs()[name]
        job = verb.job(obj, bpy.context.scene, verbs.operator_values(verb))
        assert isinstance(job, jobs.StepJob), name
        job.cancel()  # (the bake's staged keys go back)
    assert bpy.context.object.data.shape_keys is None


def _recording(monkeypatch, verbs, idname: str, calls: list) -> None:
    verb = verbs.VERBS[idname]

    def apply(plan, real=verb.apply):
        calls.append(idname)
        return real(plan)

    monkeypatch.setitem(verbs.VERBS, idname, dataclasses.replace(verb, apply=apply))


def test_the_operators_run_their_verb_from_the_registry(vb, tube, tmp_path, monkeypatch):
    obj, _arm = tube
    make_active(obj)
    verbs = vb.operators.verbs.registry
    calls = []
    for idname in ("verify", "limit_influences", "build_palette", "bake_shape_keys", "export_frames", "refresh_facts"):
        _recording(monkeypatch, verbs, idname, calls)
    assert bpy.ops.vblend.verify() == {"FINISHED"}
    assert bpy.ops.vblend.limit_influences(max_influences=2) == {"FINISHED"}
    assert bpy.ops.vblend.build_palette(profile="D3D8_NONINDEXED_4") == {"FINISHED"}
    assert bpy.ops.vblend.bake_shape_keys(use_action_range=False, frame_start=1, frame_end=3) == {"FINISHED"}
    assert bpy.ops.vblend.export_frames(filepath=str(tmp_path / "t.npz"), format="NPZ") == {"FINISHED"}
    assert bpy.ops.vblend.refresh_facts() == {"FINISHED"}
    assert calls == ["verify", "limit_influences", "build_palette", "bake_shape_keys", "export_frames", "refresh_facts"]
    assert (tmp_path / "t.npz").is_file()


def test_changes_file_offers_save(vb, monkeypatch, capsys):
    """--save follows the verb's ``changes_file``, not a list of names in the CLI."""
    verbs, cli = vb.operators.verbs.registry, vb.operators.cli
    offered = re.compile(r"^  --save +write a \.blend input back", re.M)
    assert cli.main(["verify", "--help"]) == 0
    assert not offered.search(capsys.readouterr().out)
    monkeypatch.setitem(verbs.VERBS, "verify", dataclasses.replace(verbs.VERBS["verify"], changes_file=True))
    assert cli.main(["verify", "--help"]) == 0
    out = capsys.readouterr().out
    assert offered.search(out) and "--upgrade-file" in out


def test_outputs_make_one_run_per_file_for_any_verb(vb, tmp_path, monkeypatch):
    """Several runs of one verb on one mesh, each path claimed by the runner, are the verb's ``outputs``."""
    verbs, cli = vb.operators.verbs.registry, vb.operators.cli
    blend = tmp_path / "tube.blend"
    vb.operators.verbs.demo.build_tube_rig(bpy.context.scene, bone_count=3, max_influences=2)
    bpy.ops.wm.save_as_mainfile(filepath=str(blend))
    seen = []

    def outputs(values, obj, stem):
        for n in (1, 2):
            yield argparse.Namespace(**vars(values), filepath=str(tmp_path / f"{stem}_{obj.name}_{n}.txt"))

    def apply(plan, real=verbs.VERBS["verify"].apply):
        seen.append(plan.obj.name)
        return real(plan)

    verify = dataclasses.replace(verbs.VERBS["verify"], outputs=outputs, apply=apply)
    monkeypatch.setitem(verbs.VERBS, "verify", verify)
    lines = tmp_path / "lines.jsonl"
    assert cli.main(["verify", "--frames", "1:2", "--json", str(lines), str(blend)]) == 0
    assert seen == ["Tube", "Tube"]
    # The same path twice in one run: the runner's refusal, as for the export's --output.
    monkeypatch.setitem(
        verbs.VERBS, "verify",
        dataclasses.replace(verify, outputs=lambda values, obj, stem: (argparse.Namespace(**vars(values), filepath=str(tmp_path / "one.txt")) for _ in (1, 2))),
    )
    assert cli.main(["verify", "--frames", "1:2", "--json", str(tmp_path / "again.jsonl"), str(blend)]) == 2
    assert "would be written twice in one run" in (tmp_path / "again.jsonl").read_text()


def test_the_demo_runs_each_verb_through_the_runner(vb, tmp_path, monkeypatch):
    cli = vb.operators.cli
    ran = []
    real = cli.run_variants

    def recorded(verb, obj, scene, variants, prefix=""):
        ran.append((verb.cli, obj.name))
        return real(verb, obj, scene, variants, prefix)

    monkeypatch.setattr(cli, "run_variants", recorded)
    out = tmp_path / "out"
    out.mkdir()
    assert cli.main(["demo", "--output", str(out), "--json", str(tmp_path / "demo.jsonl")]) == 0
    chain = ["verify", "limit", "verify", "palette", "bake", "export", "export"]
    assert ran == [(verb, "Tube2") for verb in chain] + [(verb, "Tube6") for verb in chain]
    assert sorted(p.name for p in out.iterdir()) == sorted(vb.operators.verbs.demo.demo_export_names())


def test_a_command_declared_in_the_registry_gets_its_grammar(vb, monkeypatch, capsys):
    verbs, cli = vb.operators.verbs.registry, vb.operators.cli
    said = []

    def run(args, io):
        io.say(f"hello {args.name}")
        said.append(io.new_line("hello:x")["verb"])
        return 0

    command = verbs.Command("hello", "say hello", lambda parser: parser.add_argument("--name", default="you"), run)
    monkeypatch.setitem(verbs.COMMANDS, "hello", command)
    assert cli.main(["--help"]) == 0
    assert re.search(r"^  hello +say hello$", capsys.readouterr().out, re.M)
    assert cli.main(["hello", "--name", "vblend"]) == 0
    assert "hello vblend" in capsys.readouterr().out and said == ["hello"]
    assert cli.main(["hello,verify"]) == 2
    assert "'hello' runs alone" in capsys.readouterr().err
