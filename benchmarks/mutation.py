"""Mutation testing of the core modules with mutmut: which changes to the code the fast tests
notice. Not part of CI (it takes an hour or more on two cores); run it by hand:

    nice -n 19 python benchmarks/mutation.py                 # every module
    nice -n 19 python benchmarks/mutation.py her rollouts    # some of them
    python benchmarks/mutation.py --report                   # scores of the last runs
    nice -n 19 python benchmarks/mutation.py --rerun-survivors her   # after adding tests

Each module is mutated in its own scratch copy of the repository (``--work``, default
``/tmp/rgcrl-mutation/<module>``; the checkout is never modified) and each mutant is
checked by the fast tests (``-m "not slow"``) of the test files that exercise that module
(``MODULES`` below), forked from one warm process by mutmut. ``envs`` is restricted to the
goal reward (``GoalReward``). The score is killed / (killed + survived); mutants that no
selected test executes count as survived. Surviving mutants are listed with
``--report --survivors`` and shown with ``mutmut show NAME`` inside the module's work
directory. Results and the explanation of every survivor: ``docs/testing.md``.

``--rerun-survivors`` re-checks only the last run's survivors against the checkout's current
tests (copied into the work directory) and keeps every other verdict of that run. It refuses
when the module's code or its test selection changed since the run (then rerun the module):
with the same code, added tests can turn a survivor into a kill but never a kill into a
survivor, so the kept kills stand as long as no test was weakened or removed.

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
               "tests/test_nonfinite_inputs.py", "tests/test_action_penalty.py"], None),
    "td3": ("rgcrl_trl/objectives/td3.py",
            ["tests/test_equations.py", "tests/test_losses.py", "tests/test_rgcac.py",
             "tests/test_nonfinite_inputs.py", "tests/test_action_penalty.py",
             "tests/test_td3_paths.py", "tests/test_bounded_target.py"], None),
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
    path = MODULES[name][0]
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
    toml = (work / "pyproject.toml").read_text() + mutmut_config(name)
    (work / "pyproject.toml").write_text(toml)
    return work


def mutmut_config(name: str) -> str:
    """The ``[tool.mutmut]`` section appended to the scratch copy's pyproject.toml."""
    path, tests, _ = MODULES[name]
    return "\n[tool.mutmut]\n" + "\n".join([
        'source_paths = ["rgcrl_trl"]',
        f'only_mutate = ["{path}"]',
        'also_copy = ["recipes", "models", "sota-check", "README.md"]',
        f"pytest_add_cli_args_test_selection = {json.dumps(tests)}",
        'pytest_add_cli_args = ["-m", "not slow", "-p", "no:cacheprovider", "-q", "-x"]',
        'process_isolation = "forkserver"',   # torch is not fork-safe after a test run
        "timeout_multiplier = 5.0",
        "timeout_constant = 20.0",
    ]) + "\n"


def run(name: str, work: Path, max_children: int) -> None:
    prepare(name, work)
    _, _, glob = MODULES[name]
    cmd = [sys.executable, "-m", "mutmut", "run", f"--max-children={max_children}"]
    if glob:
        cmd.append(glob)
    print(f"[{name}] {' '.join(cmd)} (in {work}, log {work / 'mutmut.log'})", flush=True)
    with open(work / "mutmut.log", "w") as log:
        subprocess.run(cmd, cwd=work, check=False, stdout=log, stderr=subprocess.STDOUT)


def meta_file(name: str, work: Path) -> Path:
    return work / "mutants" / (MODULES[name][0] + ".meta")


def rerun_survivors(name: str, work: Path, max_children: int) -> None:
    """Re-check the last run's survivors with the checkout's tests; keep its other verdicts."""
    path = MODULES[name][0]
    meta = meta_file(name, work)
    if not meta.is_file():
        raise SystemExit(f"[{name}] no earlier run in {work}: run the module first")
    if (work / path).read_text() != undecorate((ROOT / path).read_text()):
        raise SystemExit(f"[{name}] {path} changed since the run in {work}: rerun the module")
    if not (work / "pyproject.toml").read_text().endswith(mutmut_config(name)):
        raise SystemExit(f"[{name}] the test selection changed since the run: rerun the module")
    before = json.loads(meta.read_text())["exit_code_by_key"]
    by = results(work, MODULES[name][2])
    survivors = sorted(m for status, ms in by.items() if status not in ("killed", "timeout")
                       for m in ms)
    if not survivors:
        print(f"[{name}] no survivors to rerun")
        return
    shutil.rmtree(work / "tests")
    shutil.copytree(ROOT / "tests", work / "tests", ignore=shutil.ignore_patterns("__pycache__"))
    cmd = [sys.executable, "-m", "mutmut", "run", f"--max-children={max_children}", *survivors]
    print(f"[{name}] rerunning {len(survivors)} survivors (in {work}, log "
          f"{work / 'mutmut-rerun.log'})", flush=True)
    with open(work / "mutmut-rerun.log", "w") as log:
        subprocess.run(cmd, cwd=work, check=False, stdout=log, stderr=subprocess.STDOUT)
    # mutmut forgets every verdict of the functions an edited test file covers: put back
    # the ones of the mutants not rerun (the earlier run's kills)
    data = json.loads(meta.read_text())
    rerun = set(survivors)
    for key, code in before.items():
        if key not in rerun:
            data["exit_code_by_key"][key] = code
    meta.write_text(json.dumps(data, indent=4))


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
    parser.add_argument("--rerun-survivors", action="store_true",
                        help="re-check only the last run's survivors with the current tests")
    args = parser.parse_args(argv)
    names = args.modules or list(MODULES)
    if not args.report:
        for name in names:
            if args.rerun_survivors:
                rerun_survivors(name, args.work / name, args.max_children)
            else:
                run(name, args.work / name, args.max_children)
    report(names, args.work, args.survivors)


if __name__ == "__main__":
    main()
