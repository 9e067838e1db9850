"""Every training script shares its PPO code verbatim and imports nothing from the project but `envs`."""

import ast
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "reparam_ppo_walker.py"
SCRIPTS = sorted([ROOT / "reparam_ppo_carracing.py", *(ROOT / "baselines").glob("*.py")])
BLOCK = re.compile(r"^# === shared block (\d+):.*?^# === end of shared block \1 ===$", re.S | re.M)
PROJECT_PACKAGES = {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")}
PROJECT_PACKAGES |= {p.stem for p in ROOT.glob("*.py")}


def blocks(path: Path) -> list[str]:
    return [m.group(0) for m in BLOCK.finditer(path.read_text())]


def test_reference_has_the_shared_blocks():
    found = blocks(REFERENCE)
    assert len(found) == 2
    assert "def main(args):" in found[1] and "optimizer.step()" in found[1]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_shared_blocks_are_identical(script):
    reference, other = blocks(REFERENCE), blocks(script)
    assert len(other) == len(reference), f"{script.name} must contain the {len(reference)} shared blocks"
    for i, (a, b) in enumerate(zip(reference, other, strict=True), start=1):
        assert a == b, f"shared block {i} of {script.name} differs from {REFERENCE.name}"


@pytest.mark.parametrize("script", [REFERENCE, *SCRIPTS], ids=lambda p: p.name)
def test_scripts_import_only_envs_from_the_project(script):
    tree = ast.parse(script.read_text())
    imported = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            imported |= {alias.name.split(".")[0] for alias in node.names}
        elif isinstance(node, ast.ImportFrom) and node.module:
            imported.add(node.module.split(".")[0])
    assert imported & PROJECT_PACKAGES <= {"envs"}, f"{script.name} imports {imported & PROJECT_PACKAGES}"


if __name__ == "__main__":  # `python tests/test_consistency.py --sync`: copy the reference's blocks into every script
    import sys

    if sys.argv[1:] != ["--sync"]:
        sys.exit(f"usage: python {sys.argv[0]} --sync   (after editing the shared blocks of {REFERENCE.name})")
    reference = {m.group(1): m.group(0) for m in BLOCK.finditer(REFERENCE.read_text())}
    for script in SCRIPTS:
        text = script.read_text()
        synced = BLOCK.sub(lambda m: reference[m.group(1)], text)
        if synced != text:
            script.write_text(synced)
            print(f"synced {script.relative_to(ROOT)}")
