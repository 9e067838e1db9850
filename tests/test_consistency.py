"""Every training script shares its PPO code verbatim and imports nothing from the project but `envs`.

Verbatim: shared blocks 1 and 2 (env factory, init, GAE, truncation bootstrap, the PPO update) in all scripts, and
block 3 (main: rollout, update, curriculum, evaluation) in all baselines; a Reparam script's main is the baselines'
without the lines that feed finished episodes back to a curriculum (SPRL, ALP-GMM) and with its one agent class.
Outside the blocks: the agents (each baseline's MLPAgent / CNNAgent is the walker's / CarRacing's Agent, one
make_agent in all baselines) and the Args fields of PPO and bookkeeping (same default, same docstring); the
env-dependent defaults of the baselines (ENV_DEFAULTS) are the Reparam scripts' Args defaults. The scripts are read
with `ast`, not imported (an import takes seconds).
"""

import ast
import difflib
import re
from pathlib import Path
from typing import NamedTuple

import pytest

ROOT = Path(__file__).resolve().parents[1]
REFERENCE = ROOT / "reparam_ppo_walker.py"
SCRIPTS = sorted([ROOT / "reparam_ppo_carracing.py", *(ROOT / "baselines").glob("*.py")])
BLOCK = re.compile(r"^# === shared block (\d+):.*?^# === end of shared block \1 ===$", re.S | re.M)
PPO_BLOCKS = ("1", "2")  # in every script, as in REFERENCE
MAIN_BLOCK = "3"  # in every baseline, as in MAIN_REFERENCE; the Reparam scripts' main derives from it
PROJECT_PACKAGES = {p.name for p in ROOT.iterdir() if p.is_dir() and not p.name.startswith(".")}
PROJECT_PACKAGES |= {p.stem for p in ROOT.glob("*.py")}

BASELINES = sorted((ROOT / "baselines").glob("*.py"))
MAIN_REFERENCE = ROOT / "baselines" / "vanilla.py"
# the lines of the baselines' main that a Reparam script's main does not have: each finished episode's feedback to
# the curriculum (SPRL needs its first observation x0 and discounted return, ALP-GMM its return)
FEEDBACK_LINES = (
    'episode_x0 = [next_obs[obs_key][i].copy() for i in range(args.num_envs)] if ckpt is None else ckpt["episode_x0"]  # SPRL',
    'discounted = float(final_info["discounted_return"][i])  # SPRL compares it with V',
    'curriculum.record_episode(final_info["params"][i], ep_return, discounted, episode_x0[i])',
    "episode_x0[i] = next_obs[obs_key][i].copy()",
    'loop["episode_x0"] = episode_x0  # SPRL: the first observation of each env\'s running episode',
)
BASELINE_AGENT = "agent = make_agent(args, vec.single_observation_space, vec.single_action_space).to(device)"
REPARAM_AGENT = re.compile(  # the walker's Agent takes the spaces and psi's input range, CarRacing's also bf16
    r"agent = Agent\(vec\.single_observation_space, vec\.single_action_space(, args\.bf16)?, "
    r"psi_range=envs\.psi_range\(args\)\)\.to\(device\)"
)
REPARAM = {"walker": REFERENCE, "carracing": ROOT / "reparam_ppo_carracing.py"}  # env -> its Reparam script
AGENTS = {"MLPAgent": "walker", "CNNAgent": "carracing"}  # a baseline's agent class -> the env whose Agent it copies
# Args fields with the same annotation, default and docstring in every script
SHARED_FIELDS = (
    *("exp_name", "seed", "total_timesteps", "num_envs", "num_steps", "gamma", "gae_lambda"),
    *("num_minibatches", "update_epochs", "norm_adv", "clip_coef", "clip_vloss", "ent_coef", "vf_coef"),
    *("box_coef", "psi_input", "max_grad_norm", "target_kl", "batch_size", "num_iterations"),
)  # and the fields of envs.RunArgs (the run directory, resuming, the evaluation protocol), which every Args inherits
RUN_ARGS = ROOT / "envs" / "training.py"
SAME_DEFAULT_FIELDS = ("max_episode_steps",)  # same annotation and default; the docstring names the env's time limit
# Args fields whose default depends on the env: a Reparam script's default, a baseline's ENV_DEFAULTS[env] (and None
# in its Args); curriculum_lr_ratio only where a baseline's ENV_DEFAULTS has one (frontier, reverse), and where the
# Reparam script's default is None, its RULE_DEFAULTS["paper"] (the paper's bound rule)
ENV_FIELDS = ("env_id", "learning_rate", "anneal_lr", "async_envs", "torch_threads")
OPTIONAL_ENV_FIELDS = ("curriculum_lr_ratio",)
# None, filled by the env: Optional[T], or for a flag Annotated[Optional[bool], tyro.conf.DisallowNone] (--x / --no-x)
OPTIONAL = re.compile(r"Optional\[.+\]|Annotated\[Optional\[bool\], tyro\.conf\.DisallowNone\]")


class Field(NamedTuple):
    annotation: str
    default: str  # repr of the literal value (so that 1 != 1.0 != True), or the source text of an expression
    doc: str | None  # the string statement right after the field, as tyro reads it


def blocks(path: Path) -> dict[str, str]:
    return {m.group(1): m.group(0) for m in BLOCK.finditer(path.read_text())}


def parse(path: Path) -> tuple[str, ast.Module]:
    source = path.read_text()
    return source, ast.parse(source, filename=str(path))


def top_level(tree: ast.Module, kind, name: str):
    """The module-level class or function `name` (the last one, as Python binds it), or None."""
    found = [node for node in tree.body if isinstance(node, kind) and node.name == name]
    return found[-1] if found else None


def source_of(path: Path, kind, name: str) -> str:
    source, tree = parse(path)
    node = top_level(tree, kind, name)
    assert node is not None, f"{path.name} has no module-level {'class' if kind is ast.ClassDef else 'def'} {name}"
    return ast.get_source_segment(source, node)


def literal_text(node: ast.expr) -> str:
    try:
        return repr(ast.literal_eval(node))
    except (ValueError, TypeError, SyntaxError):
        return ast.unparse(node)  # e.g. exp_name's os.path.basename(__file__)[: -len(".py")]


def args_fields(path: Path) -> dict[str, Field]:
    _, tree = parse(path)
    args = top_level(tree, ast.ClassDef, "Args")
    assert args is not None, f"{path.name} has no class Args"
    fields, body = {}, args.body
    for i, node in enumerate(body):
        if isinstance(node, ast.AnnAssign) and isinstance(node.target, ast.Name):
            after = body[i + 1] if i + 1 < len(body) else None
            is_doc = (
                isinstance(after, ast.Expr) and isinstance(after.value, ast.Constant) and isinstance(after.value.value, str)
            )
            default = "<no default>" if node.value is None else literal_text(node.value)
            fields[node.target.id] = Field(ast.unparse(node.annotation), default, after.value.value if is_doc else None)
    return fields


def env_defaults(path: Path) -> dict[str, dict[str, ast.expr]]:
    """A baseline's module-level ENV_DEFAULTS = {env: {field: value}} as expression nodes (some entries are calls)."""
    _, tree = parse(path)
    found = [
        node.value
        for node in tree.body
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "ENV_DEFAULTS" for t in node.targets)
    ]
    assert len(found) == 1 and isinstance(found[0], ast.Dict), f"{path.name} needs one module-level ENV_DEFAULTS = {{...}}"
    out = {}
    for env, entries in zip(found[0].keys, found[0].values):
        is_call = isinstance(entries, ast.Call) and ast.unparse(entries.func) == "dict" and not entries.args
        assert isinstance(env, ast.Constant) and (isinstance(entries, ast.Dict) or is_call), (
            f"{path.name}: ENV_DEFAULTS must be a dict of dicts ({{...}} or dict(field=...))"
        )
        if is_call:
            assert all(k.arg for k in entries.keywords), f"{path.name}: ENV_DEFAULTS[{env.value!r}] has a **"
            out[env.value] = {k.arg: k.value for k in entries.keywords}
            continue
        assert all(isinstance(k, ast.Constant) for k in entries.keys), f"{path.name}: ENV_DEFAULTS[{env.value!r}] keys"
        out[env.value] = {k.value: v for k, v in zip(entries.keys, entries.values)}
    return out


def paper_rule_defaults(path: Path) -> dict[str, str]:
    """A Reparam script's module-level RULE_DEFAULTS["paper"] = {field: literal}, as repr text."""
    _, tree = parse(path)
    found = [
        node.value
        for node in tree.body
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "RULE_DEFAULTS" for t in node.targets)
    ]
    assert len(found) == 1, f"{path.name} needs one module-level RULE_DEFAULTS = {{...}}"
    return {k: repr(v) for k, v in ast.literal_eval(found[0])["paper"].items()}


def diff(a: str, b: str, name_a: str, name_b: str, limit: int = 40) -> str:
    lines = list(difflib.unified_diff(a.splitlines(), b.splitlines(), name_a, name_b, lineterm="", n=1))
    return "\n".join(lines[:limit] + ([f"... ({len(lines) - limit} more diff lines)"] if len(lines) > limit else []))


def test_references_have_the_shared_blocks():
    found, main = blocks(REFERENCE), blocks(MAIN_REFERENCE)
    assert sorted(found) == [*PPO_BLOCKS, MAIN_BLOCK] and MAIN_BLOCK in main
    assert "def ppo_update(" in found["2"] and "optimizer.step()" in found["2"] and "def compute_gae(" in found["2"]
    assert "def main(args):" in main[MAIN_BLOCK] and "ppo_update(" in main[MAIN_BLOCK]
    assert all(line in main[MAIN_BLOCK] for line in FEEDBACK_LINES) and BASELINE_AGENT in main[MAIN_BLOCK]


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_shared_blocks_are_identical(script):
    reference, other = blocks(REFERENCE), blocks(script)
    assert sorted(other) == sorted(reference), f"{script.name} must contain the shared blocks {sorted(reference)}"
    for i in PPO_BLOCKS:
        assert reference[i] == other[i], f"shared block {i} of {script.name} differs from {REFERENCE.name}"
    if script in BASELINES:
        a, b = blocks(MAIN_REFERENCE)[MAIN_BLOCK], other[MAIN_BLOCK]
        assert a == b, (
            f"shared block 3 (main) of {script.name} differs from {MAIN_REFERENCE.name}:\n{diff(a, b, 'vanilla', script.name)}"
        )


@pytest.mark.parametrize("script", REPARAM.values(), ids=lambda p: p.name)
def test_reparam_main_is_the_baselines_main_without_episode_feedback(script):
    """A diff of a Reparam script against a baseline shows only the curriculum: main differs by FEEDBACK_LINES (which
    Reparam, adapting from the value alone, does not need) and the agent's class."""
    baseline = blocks(MAIN_REFERENCE)[MAIN_BLOCK].splitlines()
    expected = [line for line in baseline if line.strip() not in FEEDBACK_LINES]
    assert len(baseline) - len(expected) == len(FEEDBACK_LINES)
    got = blocks(script)[MAIN_BLOCK].splitlines()
    agent_lines = [i for i, line in enumerate(got) if REPARAM_AGENT.fullmatch(line.strip())]
    assert len(agent_lines) == 1, f"{script.name}'s main must build its Agent once: `{REPARAM_AGENT.pattern}`"
    got[agent_lines[0]] = got[agent_lines[0]][: -len(got[agent_lines[0]].lstrip())] + BASELINE_AGENT
    if got != expected:
        pytest.fail(
            f"{script.name}'s main differs from the baselines' beyond the episode feedback:\n"
            + diff("\n".join(expected), "\n".join(got), "vanilla.py minus feedback", script.name)
        )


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


def test_the_reparam_curriculum_is_the_same_on_both_envs():
    """The Reparam section (sample, gradient, bound rules, Curriculum) of the two Reparam scripts is one text."""
    section = re.compile(r"^# === the curriculum: Reparam .*?(?=^# === shared block 2)", re.S | re.M)
    walker, carracing = (section.search(path.read_text()) for path in REPARAM.values())
    assert walker and carracing, "each Reparam script needs its '# === the curriculum: Reparam' section"
    if walker.group(0) != carracing.group(0):
        pytest.fail("the Reparam sections differ:\n" + diff(walker.group(0), carracing.group(0), "walker", "carracing"))


# -- outside the marked blocks: the agents -------------------------------------------------------------------
@pytest.mark.parametrize("cls", AGENTS)
@pytest.mark.parametrize("script", BASELINES, ids=lambda p: p.name)
def test_baseline_agents_are_the_reparam_agents(script, cls):
    reference = REPARAM[AGENTS[cls]]
    expected = source_of(reference, ast.ClassDef, "Agent")
    first, _, rest = source_of(script, ast.ClassDef, cls).partition("\n")
    renamed = re.sub(rf"^class {cls}\b", "class Agent", first) + "\n" + rest  # only the name of the class line
    if renamed != expected:
        pytest.fail(
            f"class {cls} of baselines/{script.name} differs from class Agent of {reference.name} "
            f"(apart from the name they must be identical):\n{diff(expected, renamed, reference.name, script.name)}"
        )


def test_make_agent_is_the_same_in_every_baseline():
    texts = {script.name: source_of(script, ast.FunctionDef, "make_agent") for script in BASELINES}
    groups: dict[str, list[str]] = {}
    for name, text in texts.items():
        groups.setdefault(text, []).append(name)
    if len(groups) > 1:
        common = max(groups, key=lambda t: len(groups[t]))
        odd = "\n".join(
            f"{', '.join(names)}:\n{diff(common, text, groups[common][0], names[0])}"
            for text, names in groups.items()
            if text != common
        )
        pytest.fail(f"make_agent differs between the baselines (most have the one of {', '.join(groups[common])}):\n{odd}")
    (text,) = groups
    assert "CNNAgent" in text and "MLPAgent" in text, f"the baselines' make_agent builds no MLPAgent or no CNNAgent:\n{text}"


# -- outside the marked blocks: the Args defaults ------------------------------------------------------------
@pytest.mark.parametrize("script", [REFERENCE, *SCRIPTS], ids=lambda p: p.name)
def test_args_inherit_the_run_arguments(script):
    _, tree = parse(script)
    args = top_level(tree, ast.ClassDef, "Args")
    assert [ast.unparse(b) for b in args.bases] == ["envs.RunArgs"], f"{script.name}: Args must subclass envs.RunArgs"
    _, run_tree = parse(RUN_ARGS)
    run_fields = {n.target.id for n in top_level(run_tree, ast.ClassDef, "RunArgs").body if isinstance(n, ast.AnnAssign)}
    assert {"eval_freq", "test_episodes", "resume", "runs_dir"} <= run_fields
    redefined = sorted(run_fields & set(args_fields(script)))
    assert not redefined, f"{script.name}: Args redefines envs.RunArgs fields {redefined}"


def test_reference_has_the_shared_fields():
    fields = args_fields(REFERENCE)
    missing = [f for f in (*SHARED_FIELDS, *SAME_DEFAULT_FIELDS, *ENV_FIELDS) if f not in fields]
    assert not missing, f"Args of {REFERENCE.name} has no {missing}: remove them from this test's field lists"
    undocumented = [f for f in SHARED_FIELDS if not fields[f].doc]
    assert not undocumented, f"Args fields of {REFERENCE.name} without a docstring: {undocumented}"


@pytest.mark.parametrize("script", SCRIPTS, ids=lambda p: p.name)
def test_shared_args_fields_are_identical(script):
    reference, other = args_fields(REFERENCE), args_fields(script)
    problems = []
    for name in (*SHARED_FIELDS, *SAME_DEFAULT_FIELDS):
        if name not in other:
            problems.append(f"{name}: missing")
            continue
        a, b = reference[name], other[name]
        if (a.annotation, a.default) != (b.annotation, b.default):
            problems.append(f"{name}: {b.annotation} = {b.default}, but {a.annotation} = {a.default} in {REFERENCE.name}")
        if name in SHARED_FIELDS and a.doc != b.doc:
            problems.append(f"{name}: docstring {b.doc!r}, but {a.doc!r} in {REFERENCE.name}")
    if problems:
        pytest.fail(f"Args of {script.name} differs from {REFERENCE.name}'s:\n  " + "\n  ".join(problems))


@pytest.mark.parametrize("script", BASELINES, ids=lambda p: p.name)
def test_env_defaults_are_the_reparam_scripts_defaults(script):
    defaults, fields, problems = env_defaults(script), args_fields(script), []
    assert set(defaults) == set(REPARAM), f"ENV_DEFAULTS of {script.name} has envs {sorted(defaults)}, not {sorted(REPARAM)}"
    for name in sorted({k for entries in defaults.values() for k in entries}):
        if name not in fields:
            problems.append(f"ENV_DEFAULTS sets {name}, which is no Args field")
        elif fields[name].default != "None" or not OPTIONAL.fullmatch(fields[name].annotation):
            problems.append(f"Args.{name} is {fields[name].annotation} = {fields[name].default}: must be Optional[...] = None")
    for env, reparam in REPARAM.items():
        reparam_fields = args_fields(reparam)
        entries = defaults[env]
        for name in (*ENV_FIELDS, *(f for f in OPTIONAL_ENV_FIELDS if f in entries)):
            if name not in entries or name not in reparam_fields:
                problems.append(
                    f"ENV_DEFAULTS[{env!r}] has no {name!r}" if name not in entries else f"{reparam.name} has no {name}"
                )
                continue
            value = literal_text(entries[name])
            expected = reparam_fields[name].default
            if expected == "None" and name in OPTIONAL_ENV_FIELDS:
                expected = paper_rule_defaults(reparam).get(name, expected)
            if value != expected:
                problems.append(f"ENV_DEFAULTS[{env!r}][{name!r}] = {value}, but {expected} ({reparam.name}'s Args default)")
    if problems:
        pytest.fail(f"baselines/{script.name}:\n  " + "\n  ".join(problems))


if __name__ == "__main__":  # `python tests/test_consistency.py --sync`: copy the references' blocks into the scripts
    import sys

    if sys.argv[1:] != ["--sync"]:
        sys.exit(
            f"usage: python {sys.argv[0]} --sync   (after editing a shared block of {REFERENCE.name} or {MAIN_REFERENCE.name})"
        )
    ppo, main = {i: blocks(REFERENCE)[i] for i in PPO_BLOCKS}, blocks(MAIN_REFERENCE)[MAIN_BLOCK]
    for script in SCRIPTS:
        text = script.read_text()
        wanted = {**ppo, **({MAIN_BLOCK: main} if script in BASELINES else {})}
        synced = BLOCK.sub(lambda m, wanted=wanted: wanted.get(m.group(1), m.group(0)), text)
        if synced != text:
            script.write_text(synced)
            print(f"synced {script.relative_to(ROOT)}")
    print(f"the Reparam scripts' main (block {MAIN_BLOCK}) is theirs to edit: test_reparam_main_is_the_baselines_main_...")
