"""Gradient-masking audit: every released policy of a task under every
attack, one table.

    python sota-check/audit.py --task Reach --dry-run
    python sota-check/audit.py --task Reach [--attacks mixed,strongest,random,whitebox,blackbox]
        [--learned models/adversaries/Reach] [--episodes 50] [--out docs/audit]

For each ``models/<task>/<method>_s<seed>.pt`` and each attack, it runs the Table II protocol
(``python -m rgcrl_trl.evaluate MODEL --attack A --episodes N --seed 123456+seed
--attack-config recipes/config_rgcrl.yaml --json``; one budget for every model: the recipes'
``attack`` section) into ``<out>/<task>/<model>_<attack>.json`` (skipped when it exists),
then writes ``<out>/<task>/audit.md``: success and robustness (Eq. 4) per method, pooled over
seeds x episodes, one column pair per attack. ``--learned DIR`` adds ``learned:`` for every
model with an adversary checkpoint ``DIR/<method>_s<seed>.pt`` (``recipes/adversary.py``),
tested at the budget it was trained at; ``--learned DIR1,DIR2`` gives one column per folder.
The critic attack needs a critic and released policies hold none: it is not in the default
list.

If RGCRL's advantage shrinks under the gradient-free (``random``, ``blackbox``) or learned
attacks, the table shows it: read the ratio row.
"""
from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_ATTACKS = "mixed,strongest,random,whitebox,blackbox"


def models(task: str, root: Path = ROOT / "models") -> list[tuple[str, int, Path]]:
    """``(method, seed, path)`` of the released policies of ``task`` (partial ones excluded)."""
    out = []
    for path in sorted((root / task).glob("*_s*.pt")):
        method, _, seed = path.stem.rpartition("_s")
        if seed.isdigit():
            out.append((method, int(seed), path))
    return out


def select(task: str, methods: str | None, seeds: str | None,
           root: Path = ROOT / "models") -> list[tuple[str, int, Path]]:
    """:func:`models` of ``task`` under ``root`` restricted to comma-separated ``methods`` and
    ``seeds`` (``None``: all)."""
    found = models(task, Path(root))
    if methods:
        keep = set(methods.split(","))
        found = [m for m in found if m[0] in keep]
    if seeds:
        keep_seeds = {int(x) for x in seeds.split(",")}
        found = [m for m in found if m[1] in keep_seeds]
    return found


def command(path: Path, seed: int, attack: str, episodes: int, json_out: Path,
            scale: float = 1.0) -> list[str]:
    return [sys.executable, "-m", "rgcrl_trl.evaluate", str(path), "--attack", attack,
            "--episodes", str(episodes), "--budget-episodes", str(episodes),
            "--budget-scales", f"{scale:g}", "--seed", str(123_456 + seed),
            "--attack-config", str(ROOT / "recipes" / "config_rgcrl.yaml"), "--json", str(json_out)]


def adversary_scale(path: Path) -> float:
    """The budget multiple a learned adversary was trained at (its ``adversary.budget_scale``):
    it is tested at that budget."""
    from rgcrl_trl.policy_loading import load_policy_weights

    return float(load_policy_weights(path)["config"]["adversary"]["budget_scale"])


def table(results: dict, attacks: list[str]) -> str:
    """``results[(method, attack)] = [eval JSON, ...]`` -> markdown, pooled over seeds x
    episodes, and RGCRL's robustness advantage (baseline f / RGCRL f) per attack."""
    head = "| method | seeds | " + " | ".join(f"{a}: success | {a}: f" for a in attacks) + " |"
    lines = [head, "| --- " * (2 + 2 * len(attacks)) + "|"]
    f_of = {}
    for method in sorted({m for m, _ in results}):
        cells, seeds = [], 0
        for a in attacks:
            runs = results.get((method, a), [])
            seeds = max(seeds, len(runs))
            succ = [s for r in runs for s in r["attacked"][0]["successes"]]
            rob = [x for r in runs for x in r["attacked"][0]["robustness_per_episode"]]
            if not runs:
                cells += ["-", "-"]
                continue
            f_of[method, a] = statistics.fmean(rob)
            cells += [f"{statistics.fmean(succ):.3f}", f"{f_of[method, a]:.4f} ± {statistics.pstdev(rob):.4f}"]
        lines.append(f"| {method} | {seeds} | " + " | ".join(cells) + " |")
    for method in sorted({m for m, _ in results} - {"rgcrl"}):
        ratios = [f"{f_of[method, a] / f_of['rgcrl', a]:.1f}x" if ("rgcrl", a) in f_of
                  and (method, a) in f_of and f_of["rgcrl", a] > 0 else "-" for a in attacks]
        lines.append(f"| {method} f / RGCRL f | | " + " | ".join(f" | {r}" for r in ratios) + " |")
    return "\n".join(lines) + "\n"


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--task", default="Reach")
    p.add_argument("--attacks", default=DEFAULT_ATTACKS)
    p.add_argument("--learned", default=None,
                   help="comma-separated folders of adversary checkpoints <method>_s<seed>.pt; "
                        "each is a column 'learned:<folder name>', at its training budget")
    p.add_argument("--methods", default=None,
                   help="comma-separated methods to audit (default: every released one)")
    p.add_argument("--seeds", default=None,
                   help="comma-separated seeds to audit (default: every released one)")
    p.add_argument("--episodes", type=int, default=50)
    p.add_argument("--out", default="docs/audit")
    p.add_argument("--dry-run", action="store_true")
    args = p.parse_args(argv)
    attacks = [a for a in args.attacks.split(",") if a]
    out = Path(args.out) / args.task
    found = select(args.task, args.methods, args.seeds)
    if not found:
        p.error(f"no released policy under models/{args.task}/"
                + (f" for the methods {args.methods}" if args.methods else ""))
    results: dict = {}
    for method, seed, path in found:
        todo = [(a, a, 1.0) for a in attacks]
        for folder in [Path(d) for d in (args.learned or "").split(",") if d]:
            adv = folder / f"{method}_s{seed}.pt"
            if adv.is_file():
                todo.append((f"learned:{folder.name}", f"learned:{adv}", adversary_scale(adv)))
        for label, attack, scale in todo:
            js = out / f"{method}_s{seed}_{label.replace(':', '_')}.json"
            cmd = command(path, seed, attack, args.episodes, js, scale)
            if args.dry_run:
                print(" ".join(cmd))
                continue
            if not js.is_file():
                out.mkdir(parents=True, exist_ok=True)
                if subprocess.run(cmd, cwd=ROOT, stdout=subprocess.DEVNULL).returncode != 0:
                    print(f"[audit] failed: {' '.join(cmd)}", file=sys.stderr)
                    return 1
            results.setdefault((method, label), []).append(json.loads(js.read_text()))
    if not args.dry_run:
        labels = attacks + sorted({k[1] for k in results if k[1].startswith("learned:")})
        (out / "audit.md").write_text(table(results, labels))
        print((out / "audit.md").read_text())
    return 0


if __name__ == "__main__":
    sys.exit(main())
