"""Mutation testing of the core modules with mutmut: which changes to the code the fast tests
notice. Not part of CI (it takes an hour or more on two cores); run it by hand:

    nice -n 19 python benchmarks/mutation.py                 # every module
    nice -n 19 python benchmarks/mutation.py her rollouts    # some of them
    python benchmarks/mutation.py --report                   # scores of the last runs

Each module is mutated in its own scratch copy of the repository (``--work``, default
``/tmp/rgcrl-mutation/<module>``; the checkout is never modified) and each mutant is
checked by the fast tests (``-m "not slow"``) of the test files that exercise that module
(``MODULES`` below), forked from one warm process by mutmut. ``envs`` is restricted to the
goal reward (``GoalReward``). The score is killed / (killed + survived); mutants that no
selected test executes count as survived. Surviving mutants are listed with
``--report --survivors`` and shown with ``mutmut show NAME`` inside the module's work
directory. Results and the explanation of every survivor: ``docs/testing.md``.

Needs ``pip install mutmut==3.10.0`` in the environment that runs it.
"""
from __future__ import annotations

import argparse
import ast
import json
import re
import shutil
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

def deselect(*node_ids: str) -> list[str]:
    """pytest arguments leaving out the tests whose node ids start with ``node_ids``."""
    return [arg for node in node_ids for arg in ("--deselect", node)]


#: module -> (file, test files whose fast tests check it, mutant-name glob or None for all)
MODULES = {
    "perturbation": ("rgcrl_trl/attacks/perturbation.py",
                     ["tests/test_attacks.py", "tests/test_equations.py",
                      "tests/test_nonfinite_inputs.py",
                      # two thirds of test_attacks' time, testing the attacks, not the set
                      # (the per-block budgets of every attack: test_equations.py)
                      *deselect("tests/test_attacks.py::test_every_attack_stays_in_budget",
                                "tests/test_attacks.py::test_seeded_runs_repeat_exactly",
                                "tests/test_attacks.py::test_mixed_draws_and_records_kind",
                                "tests/test_attacks.py::test_observation_attack_env",
                                "tests/test_attacks.py::test_strongest_is_never_weaker")], None),
    "objective": ("rgcrl_trl/attacks/objective.py",
                  ["tests/test_attacks.py", "tests/test_equations.py"], None),
    "rgcac": ("rgcrl_trl/objectives/rgcac.py",
              ["tests/test_equations.py", "tests/test_rgcac.py", "tests/test_losses.py",
               "tests/test_nonfinite_inputs.py"], None),
    "td3": ("rgcrl_trl/objectives/td3.py",
            ["tests/test_equations.py", "tests/test_losses.py", "tests/test_rgcac.py",
             "tests/test_nonfinite_inputs.py", "tests/test_action_penalty.py"], None),
    "her": ("rgcrl_trl/her.py", ["tests/test_her.py"], None),
    "rollouts": ("rgcrl_trl/rollouts.py",
                 ["tests/test_protocol_scripted.py", "tests/test_evaluate.py"], None),
    "envs": ("rgcrl_trl/envs.py", ["tests/test_envs.py", "tests/test_her.py",
                                   "tests/test_equations.py"],
             "rgcrl_trl.envs.xǁGoalRewardǁ*"),
}
COPY = ["rgcrl_trl", "tests", "recipes", "models", "sota-check", "pyproject.toml", "README.md"]


def undecorate(source: str) -> str:
    """``@deco def f`` -> ``def f`` followed by ``f = deco(f)`` (same behaviour).

    mutmut leaves decorated functions alone (it cannot trampoline them); written this way
    their bodies are mutated too (``@torch.no_grad()`` evaluations, ``@property``,
    ``@dispatch``). ``staticmethod`` / ``classmethod`` stay, mutmut handles them."""
    lines = source.splitlines(keepends=True)
    edits = []   # (first decorator line, def line, end line, indent, name, decorators)
    for node in ast.walk(ast.parse(source)):
        body = getattr(node, "body", None)
        for child in body if isinstance(body, list) else []:
            if not isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef)):
                continue
            decos = [ast.get_source_segment(source, d) for d in child.decorator_list]
            if not decos or any(d in ("staticmethod", "classmethod") for d in decos):
                continue
            start = min(d.lineno for d in child.decorator_list) - 1
            indent = lines[child.lineno - 1][:child.col_offset]
            edits.append((start, child.lineno - 1, child.end_lineno, indent, child.name, decos))
    for start, def_line, end, indent, fname, decos in sorted(edits, reverse=True):
        wrapped = fname
        for d in reversed(decos):
            wrapped = f"({d})({wrapped})"
        lines[end:end] = [f"{indent}{fname} = {wrapped}\n"]
        del lines[start:def_line]
    return "".join(lines)


def prepare(name: str, work: Path) -> Path:
    """A scratch copy of the repository whose pyproject.toml configures mutmut for ``name``."""
    path, tests, _ = MODULES[name]
    if work.exists():
        shutil.rmtree(work)
    work.mkdir(parents=True)
    for entry in COPY:
        src = ROOT / entry
        if src.is_dir():
            shutil.copytree(src, work / entry, ignore=shutil.ignore_patterns("__pycache__"))
        elif src.is_file():
            shutil.copy2(src, work / entry)
    target = work / path
    target.write_text(undecorate(target.read_text()))
    toml = (work / "pyproject.toml").read_text()
    toml += "\n[tool.mutmut]\n" + "\n".join([
        'source_paths = ["rgcrl_trl"]',
        f'only_mutate = ["{path}"]',
        'also_copy = ["recipes", "models", "sota-check", "README.md"]',
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}",
        'pytest_add_cli_args = ["-m", "not slow", "-p", "no:cacheprovider", "-q", "-x"]',
        'process_isolation = "forkserver"',   # torch is not fork-safe after a test run
        "timeout_multiplier = 5.0",
        "timeout_constant = 20.0",
    ]) + "\n"
    (work / "pyproject.toml").write_text(toml)
    return work


def run(name: str, work: Path, max_children: int) -> None:
    prepare(name, work)
    _, _, glob = MODULES[name]
    cmd = [sys.executable, "-m", "mutmut", "run", f"--max-children={max_children}"]
    if glob:
        cmd.append(glob)
    print(f"[{name}] {' '.join(cmd)} (in {work}, log {work / 'mutmut.log'})", flush=True)
    with open(work / "mutmut.log", "w") as log:
        subprocess.run(cmd, cwd=work, check=False, stdout=log, stderr=subprocess.STDOUT)


def results(work: Path, glob: str | None) -> dict[str, list[str]]:
    """``{status: [mutant names]}`` from ``mutmut results --all true``."""
    out = subprocess.run([sys.executable, "-m", "mutmut", "results", "--all", "true"],
                         cwd=work, capture_output=True, text=True).stdout
    by_status: dict[str, list[str]] = {}
    pattern = None if glob is None else re.compile(re.escape(glob).replace(r"\*", ".*"))
    for line in out.splitlines():
        if ":" not in line:
            continue
        mutant, status = (part.strip() for part in line.rsplit(":", 1))
        if pattern is not None and not pattern.fullmatch(mutant):
            continue
        by_status.setdefault(status, []).append(mutant)
    return by_status


def report(names, base: Path, survivors: bool) -> None:
    for name in names:
        work = base / name
        if not (work / "mutants").is_dir():
            print(f"{name:13s} not run")
            continue
        by = results(work, MODULES[name][2])
        killed = len(by.get("killed", [])) + len(by.get("timeout", []))
        kept = {k: v for k, v in by.items() if k not in ("killed", "timeout")}
        alive = sum(len(v) for v in kept.values())
        score = killed / (killed + alive) if killed + alive else float("nan")
        detail = ", ".join(f"{k} {len(v)}" for k, v in sorted(by.items()))
        print(f"{name:13s} {score:6.1%}  ({detail})")
        if survivors:
            for status, mutants in sorted(kept.items()):
                for m in mutants:
                    print(f"    {status}: {m}")


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("modules", nargs="*", choices=[[], *MODULES], default=[],
                        help=f"modules to mutate (default all: {', '.join(MODULES)})")
    parser.add_argument("--work", type=Path, default=Path("/tmp/rgcrl-mutation"),
                        help="scratch directory, one sub-folder per module")
    parser.add_argument("--max-children", type=int, default=1,
                        help="mutants tested at once (default 1: two cores beside trainings)")
    parser.add_argument("--report", action="store_true", help="only print the last results")
    parser.add_argument("--survivors", action="store_true", help="list surviving mutants")
    args = parser.parse_args(argv)
    names = args.modules or list(MODULES)
    if not args.report:
        for name in names:
            run(name, args.work / name, args.max_children)
    report(names, args.work, args.survivors)


if __name__ == "__main__":
    main()
