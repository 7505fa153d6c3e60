"""Safety, checked on the source itself (AST, not grep, so comments and strings do not
count): YAML only through safe loading, checkpoints only with torch.load(weights_only=True),
no pickle of files others could write, no shell strings, no eval; and artifacts written
with the user's umask."""
from __future__ import annotations

import ast
import functools
import os
import stat
import subprocess
import sys
from pathlib import Path

import pytest

from reliability_helpers import PIPELINE, REPO, TOY, complete_artifacts

SHIPPED = ["lib", "stages", "tools"]  # what a user runs (bench/ and tests/ are developer scripts)
# pickle.load of a file that only our own submitit job wrote (in the job folder of the store):
# a trust decision recorded here, so a new pickle.load anywhere else fails this test.
PICKLE_ALLOWED = {"lib/dshgs/cluster/submit.py": "submitit's own result files of the jobs we submitted"}


@functools.lru_cache(maxsize=1)
def _sources() -> tuple:
    out = []
    for top in SHIPPED:
        for p in sorted((REPO / top).rglob("*.py")):
            if "__pycache__" not in p.parts:
                out.append((p.relative_to(REPO).as_posix(), ast.parse(p.read_text(), filename=str(p))))
    return tuple(out)


def _dotted(node) -> str:
    parts = []
    while isinstance(node, ast.Attribute):
        parts.append(node.attr)
        node = node.value
    if isinstance(node, ast.Name):
        parts.append(node.id)
    elif parts:  # a method of a call's result, e.g. build(...).eval(): not a bare eval
        parts.append("<expr>")
    return ".".join(reversed(parts))


def _calls():
    for rel, tree in _sources():
        for node in ast.walk(tree):
            if isinstance(node, ast.Call):
                yield rel, node, _dotted(node.func)


def _kw(node: ast.Call, name: str):
    for k in node.keywords:
        if k.arg == name:
            return k.value
    return None


def _is_const(v, value) -> bool:
    return isinstance(v, ast.Constant) and v.value is value


def test_the_scan_sees_the_code():
    names = [n for _, _, n in _calls()]
    assert "yaml.safe_load" in names and "torch.load" in names and len(names) > 1000


def test_yaml_only_through_safe_load():
    bad = []
    for rel, node, name in _calls():
        if name in ("yaml.load", "yaml.load_all", "yaml.unsafe_load", "yaml.unsafe_load_all", "yaml.full_load",
                    "yaml.full_load_all"):
            loader = _kw(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if not (loader is not None and _dotted(loader) in ("yaml.SafeLoader", "yaml.CSafeLoader")):
                bad.append(f"{rel}:{node.lineno} {name}")
    for rel, tree in _sources():
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr in ("UnsafeLoader", "FullLoader", "Loader") \
                    and _dotted(node.value) == "yaml":
                bad.append(f"{rel}:{node.lineno} yaml.{node.attr}")
    assert not bad, bad


def test_torch_load_always_weights_only():
    bad = [f"{rel}:{node.lineno}" for rel, node, name in _calls()
           if name in ("torch.load", "torch.serialization.load") and not _is_const(_kw(node, "weights_only"), True)]
    assert not bad, f"torch.load without weights_only=True: {bad}"


def test_numpy_never_unpickles():
    bad = [f"{rel}:{node.lineno}" for rel, node, name in _calls()
           if name in ("np.load", "numpy.load") and _kw(node, "allow_pickle") is not None
           and not _is_const(_kw(node, "allow_pickle"), False)]
    assert not bad, bad


def test_pickle_only_where_recorded():
    found = {}
    for rel, node, name in _calls():
        if name in ("pickle.load", "pickle.loads", "pickle.Unpickler", "dill.load", "joblib.load",
                    "cloudpickle.load", "torch.jit.load"):
            found.setdefault(rel, []).append(node.lineno)
    assert set(found) <= set(PICKLE_ALLOWED), {k: v for k, v in found.items() if k not in PICKLE_ALLOWED}


def test_no_shell_strings_and_no_eval():
    bad = []
    for rel, node, name in _calls():
        shell = _kw(node, "shell")
        if shell is not None and not _is_const(shell, False):
            bad.append(f"{rel}:{node.lineno} {name}(shell=...)")
        if name in ("os.system", "os.popen", "subprocess.getoutput", "subprocess.getstatusoutput",
                    "eval", "exec", "os.execl", "os.execlp", "os.execvp", "os.spawnl", "commands.getoutput"):
            bad.append(f"{rel}:{node.lineno} {name}")
        if name.startswith("subprocess.") and name.split(".")[-1] in ("run", "Popen", "call", "check_call",
                                                                        "check_output") and node.args:
            cmd = node.args[0]
            if isinstance(cmd, (ast.JoinedStr, ast.BinOp)) or (isinstance(cmd, ast.Constant)
                                                               and isinstance(cmd.value, str)):
                bad.append(f"{rel}:{node.lineno} {name} with a command string")
    assert not bad, bad


def test_no_private_temp_files_renamed_into_the_store():
    """mkstemp/mkdtemp make 0600/0700 entries that keep their mode when renamed into place;
    the store's writers must not use them (io.atomic_write and write_colmap do not)."""
    bad = []
    for rel, node, name in _calls():
        if name in ("tempfile.mkstemp", "tempfile.mkdtemp") and rel.startswith(("lib/dshgs/io.py",
                                                                                 "lib/dshgs/pipeline/",
                                                                                 "stages/")):
            bad.append(f"{rel}:{node.lineno} {name}")
    assert not bad, bad


def _modes(root: Path) -> dict[str, int]:
    out = {}
    for p in [root, *root.rglob("*")]:
        if p.is_symlink():
            continue
        out[p.relative_to(root).as_posix() or "."] = stat.S_IMODE(p.stat().st_mode)
    return out


def _run_with_umask(umask: int, args: list, env=None) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "dshgs.cli", *map(str, args)], capture_output=True, text=True,
                          preexec_fn=lambda: os.umask(umask), timeout=600, env=env)


@pytest.mark.parametrize("umask", [0o027, 0o002])
def test_artifacts_get_the_users_umask(tmp_path, tiny_frames, umask):
    """Every folder and file of the store (toy pipeline, with a checkpointing stage) has
    exactly 0777/0666 minus the umask: not more open, and not private either."""
    art = tmp_path / "art"
    r = _run_with_umask(umask, ["run", tiny_frames, "--name", "t", "--config", TOY, "--artifacts", art,
                                "--no-progress", "--device", "cpu", "--set", "slow.steps=3"])
    assert r.returncode == 0, r.stderr
    modes = _modes(art)
    assert len(modes) > 15
    want_dir, want_file = 0o777 & ~umask, 0o666 & ~umask
    wrong = {rel: oct(m) for rel, m in modes.items()
             if m != (want_dir if (art / rel).is_dir() else want_file)}
    assert not wrong, f"umask {oct(umask)}: {wrong}"


def test_real_stages_and_colmap_models_get_the_users_umask(tmp_path):
    """The real pipeline's writers (PNG, EXR, NPZ, JSON) through 03_classify, and write_colmap
    (a folder renamed into place), under umask 027."""
    from dshgs.synth import generate

    scene = generate("tripod", tmp_path / "scene", frames=3, size=(48, 32), progress=False)
    art = tmp_path / "art"
    r = _run_with_umask(0o027, ["run", scene, "--name", "t", "--config", PIPELINE, "--artifacts", art,
                                "--no-progress", "--device", "cpu", "--until", "03_classify",
                                "--set", "sam2.backend=classical"])
    assert r.returncode == 0, r.stderr
    wrong = {rel: oct(m) for rel, m in _modes(art).items()
             if m != (0o750 if (art / rel).is_dir() else 0o640)}
    assert not wrong, wrong
    assert {k[1] for k in complete_artifacts(art)} == {"00_source", "01_sam2", "02_roma", "03_classify"}

    import pycolmap

    from dshgs import io

    rec = pycolmap.Reconstruction()
    old = os.umask(0o027)
    try:
        io.write_colmap(tmp_path / "model" / "sparse", rec)
    finally:
        os.umask(old)
    modes = _modes(tmp_path / "model" / "sparse")
    assert modes["."] == 0o750 and all(m == 0o640 for rel, m in modes.items() if rel != "."), modes
