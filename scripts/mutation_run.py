"""Mutation testing of the modules that move or stop the arm and compute its numbers.

Run through ``scripts/mutation.sh`` (see its header). For each module of
``scripts/mutation_targets.txt`` (or the subset named on the command line) this

1. copies the tree (tracked and untracked-but-not-ignored files, plus any built extension
   ``*.so`` inside ``dhlearn/``) into ``.mutation/<module>/`` so the work tree is never touched;
2. writes there a ``pyproject.toml`` whose ``[tool.mutmut]`` table is this repository's plus
   ``only_mutate = [module]`` and ``pytest_add_cli_args_test_selection = [its test files]``;
3. runs ``mutmut run`` in that copy (mutmut then runs each mutant against only the tests that
   call the mutated function, with its per-mutant timeout);
4. reads mutmut's verdicts, the diff of every mutant not killed, and writes
   ``benchmarks/results/mutation.json`` (per module, kept across subset runs) and
   ``benchmarks/results/mutation.md`` (the report).

Every surviving (or timed-out / suspicious) mutant is matched against
``scripts/mutation_notes.toml``, which explains why it is equivalent; an unmatched survivor is
printed as UNEXPLAINED. Mutants that survived the module's first recorded run (the baseline
before the new tests) and are killed now are named with the test that kills them, found by
running the module's test files against that mutant with ``pytest -x``.
"""

from __future__ import annotations

import argparse
import datetime as _dt
import json
import os
import re
import shutil
import subprocess
import sys
import time
import tomllib
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
TARGETS = ROOT / "scripts" / "mutation_targets.txt"
NOTES = ROOT / "scripts" / "mutation_notes.toml"
NOTES_DIR = ROOT / "scripts" / "mutation_notes.d"
STAGE = ROOT / ".mutation"
RESULTS_JSON = ROOT / "benchmarks" / "results" / "mutation.json"
RESULTS_MD = ROOT / "benchmarks" / "results" / "mutation.md"

# mutmut's exit-code verdicts (mutmut.stats.status_by_exit_code), grouped as the report counts them
KILLED = {1, 3}
SURVIVED = {0}
TIMEOUT = {36, 24, -24, 152, 255}
NO_TESTS = {5, 33}


def read_targets() -> dict[str, tuple[list[str], list[str]]]:
    """module path -> (its test files, the functions to mutate; [] for all of them)."""
    targets: dict[str, tuple[list[str], list[str]]] = {}
    for n, line in enumerate(TARGETS.read_text().splitlines(), 1):
        line = line.split("#", 1)[0].strip()
        if not line:
            continue
        target, *tests = line.split()
        module, _, sel = target.partition("::")
        if not module.endswith(".py") or not tests:
            sys.exit(f"{TARGETS.name}:{n}: want `module.py[::fn,Class.method] test-file ...`, got {line!r}")
        targets[module] = (tests, [f for f in sel.split(",") if f])
    return targets


def mutant_globs(module: str, functions: list[str]) -> list[str]:
    """mutmut's mutant names of the given functions (`fn`, `Class.method`), as globs."""
    dotted = module.removesuffix(".py").replace("/", ".")
    out = []
    for f in functions:
        cls, _, meth = f.rpartition(".")
        out.append(f"{dotted}.xǁ{cls}ǁ{meth}__mutmut_*" if cls else f"{dotted}.x_{f}__mutmut_*")
    return out


def read_notes() -> list[dict]:
    """The [[equivalent]] entries of scripts/mutation_notes.toml and of scripts/mutation_notes.d/*.toml
    (one file a module, so that work on two modules never edits the same file)."""
    notes: list[dict] = []
    for path in [NOTES, *sorted(NOTES_DIR.glob("*.toml"))]:
        if not path.exists():
            continue
        entries = tomllib.loads(path.read_text()).get("equivalent", [])
        for i, note in enumerate(entries):
            missing = {"module", "function", "mutated"} - set(note) | ({"why"} if "why" not in note and "killed_by" not in note else set())
            if missing:
                sys.exit(f"{path.relative_to(ROOT)}: [[equivalent]] #{i + 1} lacks {sorted(missing)}")
        notes += entries
    return notes


def annotate(entry: dict, module: str, notes: list[dict]) -> None:
    """Attach the matching note's reason (same module, function and mutated line) to a survivor."""
    entry.pop("why", None)
    norm = lambda t: " ".join(t.split())  # noqa: E731 - spacing inside a line does not matter
    for note in notes:
        wanted = [note["mutated"]] if isinstance(note["mutated"], str) else note["mutated"]
        if note["module"] == module and note["function"] == entry["function"] and \
                norm(entry["mutated"]) in [norm(w) for w in wanted]:
            if "killed_by" in note:  # a test added after the module's last run, checked by applying the mutant
                entry["why"] = (f"killed by `{note['killed_by']}`, added after this run (checked by applying the "
                                f"mutant by hand; the next run measures it)")
            else:
                entry["why"] = " ".join(note["why"].split())
            return


def toml_value(v) -> str:
    # JSON strings, numbers, booleans and lists of them are valid TOML
    return json.dumps(v)


def stage_tree(module: str, tests: list[str]) -> Path:
    """Copy the tree into .mutation/<slug>/ with the module's mutmut table; return the folder."""
    slug = module.removesuffix(".py").replace("/", ".")
    stage = STAGE / slug
    if stage.exists():
        shutil.rmtree(stage)
    stage.mkdir(parents=True)
    files = subprocess.run(
        ["git", "ls-files", "-co", "--exclude-standard", "-z"], cwd=ROOT, check=True, capture_output=True
    ).stdout.decode().split("\0")
    # a built C extension is ignored by git but is part of what the tests import
    files += [str(p.relative_to(ROOT)) for p in (ROOT / "dhlearn").rglob("*.so")]
    for rel in filter(None, files):
        src = ROOT / rel
        if not src.is_file() or rel.startswith(".mutation/"):
            continue
        dst = stage / rel
        dst.parent.mkdir(parents=True, exist_ok=True)
        shutil.copy2(src, dst)

    pyproject = (ROOT / "pyproject.toml").read_text()
    table = dict(tomllib.loads(pyproject).get("tool", {}).get("mutmut", {}))
    # mutmut copies the package, tests/ and also_copy into mutants/: give it everything else the
    # tests read beside the package (docs, firmware headers, configs, ...), whatever the tree holds
    table["also_copy"] = sorted(
        {p.name for p in stage.iterdir() if p.name not in ("dhlearn", "tests", "pyproject.toml", "mutmut.log")}
        | set(table.get("also_copy", []))
    )
    table["only_mutate"] = [module]
    table["pytest_add_cli_args_test_selection"] = tests
    # drop this repository's [tool.mutmut] table (up to the next table header) and append ours
    kept = re.sub(r"(?ms)^\[tool\.mutmut\]\n.*?(?=^\[|\Z)", "", pyproject)
    kept += "\n[tool.mutmut]\n" + "".join(f"{k} = {toml_value(v)}\n" for k, v in table.items())
    (stage / "pyproject.toml").write_text(kept)
    return stage


def mutmut_env() -> dict[str, str]:
    env = dict(os.environ)
    # mutmut puts its mutants/ copy first on sys.path; an inherited PYTHONPATH to the work tree
    # would let the tests import the unmutated package instead
    env.pop("PYTHONPATH", None)
    # one thread per test process: the machine is 2 shared cores, and mutants run in parallel
    env.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", MPLBACKEND="Agg", PYTHONHASHSEED="0")
    return env


def mutmut(stage: Path, *args: str, log=None, check=True) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "mutmut", *args],
        cwd=stage,
        env=mutmut_env(),
        check=check,
        text=True,
        stdout=log if log is not None else subprocess.PIPE,
        stderr=subprocess.STDOUT if log is not None else subprocess.PIPE,
    )


_DIFF_HELPER = """
import json, sys
from mutmut.mutation.diff_apply import get_diff_for_mutant
module, names = json.load(sys.stdin)
json.dump({n: get_diff_for_mutant(n, path=module) for n in names}, sys.stdout)
"""


def diffs(stage: Path, module: str, names: list[str]) -> dict[str, str]:
    """mutmut's diff (of the mutated function) of each mutant, in one process."""
    if not names:
        return {}
    out = subprocess.run([sys.executable, "-c", _DIFF_HELPER], cwd=stage, env=mutmut_env(), check=True, text=True,
                         input=json.dumps([module, names]), capture_output=True).stdout
    return json.loads(out)


def mutant_function(name: str, module: str) -> str:
    """`dhlearn.x.y.x_fn__mutmut_3` -> `fn`; `dhlearn.x.y.xǁCǁm__mutmut_1` -> `C.m`."""
    stem = name.split(module.removesuffix(".py").replace("/", ".") + ".", 1)[-1]
    stem = stem.rsplit("__mutmut_", 1)[0]
    if stem.startswith("xǁ"):
        return ".".join(stem[2:].split("ǁ"))
    return stem.removeprefix("x_")


def parse_diff(diff: str, module: str, stage: Path, function: str) -> tuple[int | None, str, str]:
    """-> (line in the module, the original line(s), the mutated line(s)), from mutmut's diff of
    the mutated function (whose hunk offsets count from the function's first line)."""
    lines = diff.splitlines()
    removed = [l[1:] for l in lines if l.startswith("-") and not l.startswith("---")]
    added = [l[1:] for l in lines if l.startswith("+") and not l.startswith("+++")]
    orig = "\n".join(x.strip() for x in removed) or "(nothing)"
    new = "\n".join(x.strip() for x in added) or "(line removed)"
    line = None
    m = re.search(r"^@@ -(\d+)", diff, re.M)
    if m and removed:
        # offset of the first removed line inside the function
        k = int(m.group(1)) - 1
        for l in lines[[i for i, l in enumerate(lines) if l.startswith("@@")][0] + 1:]:
            if l.startswith("-"):
                break
            k += 1
        src = (stage / module).read_text().splitlines()
        name = function.rsplit(".", 1)[-1]
        starts = [i for i, x in enumerate(src) if re.match(rf"\s*(async\s+)?def {re.escape(name)}\(", x)]
        for st in starts:
            # a method's diff is dedented: compare without the indentation
            if st + k < len(src) and src[st + k].strip() == removed[0].strip():
                line = st + k + 1
                break
    return line, orig, new


def killer(stage: Path, tests: list[str], name: str) -> str:
    """The first test (in file order) of ``tests`` that fails with mutant ``name`` active, or ''."""
    env = mutmut_env()
    env["MUTANT_UNDER_TEST"] = name
    out = subprocess.run(
        [sys.executable, "-m", "pytest", "-x", "-q", "-p", "no:cacheprovider", "-p", "no:randomly", *tests],
        cwd=stage / "mutants", env=env, text=True, capture_output=True,
    ).stdout
    m = re.search(r"^(?:FAILED|ERROR) (\S+)", out, re.M)
    return m.group(1) if m else ""


def killers(stage: Path, present: list[str], old_tests: list[str], names: list[str], jobs: int) -> list[str]:
    """Name the killing test of each mutant: the test files new since the baseline first (a mutant
    that survived the baseline can only die by a new or changed test), then all of them."""
    from concurrent.futures import ThreadPoolExecutor

    new = [t for t in present if t not in old_tests]

    def one(name: str) -> str:
        return (new and killer(stage, new, name)) or killer(stage, present, name) or "(not reproduced outside mutmut)"

    with ThreadPoolExecutor(max(1, jobs)) as pool:
        return list(pool.map(one, names))


def run_module(module: str, tests: list[str], functions: list[str], jobs: int, previous: dict | None,
               notes: list[dict], name_killers: bool = True) -> dict:
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    if not (ROOT / module).exists():
        return dict(module=module, date=date, status="not run", reason=f"{module} is not in the tree (not landed)")
    present = [t for t in tests if (ROOT / t).exists()]
    for t in sorted(set(tests) - set(present)):
        print(f"mutation: {module}: test file {t} does not exist, skipped")
    if not present:
        return dict(module=module, date=date, status="not run", reason="none of its test files exists")

    stage = stage_tree(module, present)
    print(f"mutation: {module} against {' '.join(present)} (in {stage.relative_to(ROOT)})", flush=True)
    t0 = time.monotonic()
    with open(stage / "mutmut.log", "w") as log:
        rc = mutmut(stage, "run", "--max-children", str(jobs), *mutant_globs(module, functions), log=log,
                    check=False).returncode
    wall = time.monotonic() - t0
    meta = stage / "mutants" / (module + ".meta")
    if rc != 0 or not meta.exists():
        tail = (stage / "mutmut.log").read_text()[-3000:]
        return dict(module=module, date=date, status="failed", reason=f"mutmut exited {rc}", log_tail=tail,
                    wall_s=round(wall, 1))

    codes: dict[str, int | None] = json.loads(meta.read_text())["exit_code_by_key"]
    if functions:  # only the selected functions were run
        codes = {k: v for k, v in codes.items() if mutant_function(k, module) in functions}
    counts, survivors, diff_of = verdicts(stage, module, codes, notes)

    # the baseline: the survivors of this module's first recorded run, kept across runs
    baseline = (previous or {}).get("baseline_survivors")
    if baseline is None:
        baseline = [dict(function=s["function"], line=s["line"], original=s["original"], mutated=s["mutated"])
                    for s in survivors if s["kind"] in ("survived", "no_tests")]
    now_alive = {(s["function"], s["mutated"]) for s in survivors}
    old_tests = (previous or {}).get("baseline_tests") or (previous or {}).get("tests") or present
    killed_now, to_name = [], []
    for b in baseline:
        if (b["function"], b["mutated"]) in now_alive:
            continue
        name = find_mutant(stage, module, codes, b, diff_of)
        b = dict(b)
        if name is None:
            b["killed_by"] = "(mutant no longer generated: the code changed)"
        elif codes[name] in TIMEOUT:
            b["killed_by"] = "(times out now)"
        else:
            to_name.append((b, name))
        killed_now.append(b)
    if name_killers:
        for (b, _), test in zip(to_name, killers(stage, present, old_tests, [n for _, n in to_name], jobs)):
            b["killed_by"] = test
    else:  # one pytest run per mutant: minutes for a module with many; the run itself says it died
        for b, _ in to_name:
            b["killed_by"] = "(killed in this run; the killing test not looked up: --no-killer-names)"

    # a mutant no test reaches is a mutant not caught: it stays in the denominator
    score = 100.0 * (counts["killed"] + counts["timeout"]) / counts["tried"] if counts["tried"] else 0.0
    return dict(module=module, date=date, status="run", tests=present, wall_s=round(wall, 1), **counts,
                score=round(score, 1), survivors=survivors, baseline_survivors=baseline, baseline_tests=old_tests,
                baseline_killed=killed_now)


def verdicts(stage: Path, module: str, codes: dict[str, int | None], notes: list[dict]) -> tuple[dict, list, dict]:
    """-> (counts by verdict, the mutants not killed with their diffs and notes, diff by mutant name)."""
    counts = dict(tried=len(codes), killed=0, survived=0, timeout=0, no_tests=0, other=0)
    survivors = []
    alive = [n for n, c in codes.items() if c not in KILLED and c not in TIMEOUT]
    diff_of = diffs(stage, module, alive)
    for name, code in sorted(codes.items(), key=lambda kv: int(kv[0].rsplit("_", 1)[1]) if kv[0][-1].isdigit() else 0):
        kind = ("killed" if code in KILLED else "survived" if code in SURVIVED else "timeout" if code in TIMEOUT
                else "no_tests" if code in NO_TESTS else "other")
        counts[kind] += 1
        if kind in ("killed", "timeout"):
            continue
        fn = mutant_function(name, module)
        line, orig, new = parse_diff(diff_of[name], module, stage, fn)
        entry = dict(name=name, kind=kind, code=code, function=fn, line=line, original=orig, mutated=new)
        annotate(entry, module, notes)
        survivors.append(entry)
    return counts, survivors, diff_of


def record_partial(module: str, functions: list[str], notes: list[dict], previous: dict | None) -> dict:
    """An interrupted run (its stage kept under .mutation/): the verdicts of the mutants done so
    far, recorded as 'not run' (its score would not be the module's) with those not killed listed."""
    date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
    stage = STAGE / module.removesuffix(".py").replace("/", ".")
    meta = stage / "mutants" / (module + ".meta")
    if not meta.exists():
        sys.exit(f"mutation: {module}: no interrupted run in {stage.relative_to(ROOT)} to record")
    codes = json.loads(meta.read_text())["exit_code_by_key"]
    if functions:
        codes = {k: v for k, v in codes.items() if mutant_function(k, module) in functions}
    total = len(codes)
    done = {k: v for k, v in codes.items() if v is not None}
    counts, survivors, _ = verdicts(stage, module, done, notes)
    caught = counts["killed"] + counts["timeout"]
    reason = (f"interrupted for time after {len(done)} of {total} mutants: {counts['killed']} killed, "
              f"{counts['timeout']} timed out, {len(done) - caught} not killed "
              f"({100.0 * caught / max(len(done), 1):.1f} % of those tried); the mutants not killed are listed below")
    keep = {k: v for k, v in (previous or {}).items() if k in ("baseline_survivors", "baseline_tests")}
    rec = dict(module=module, date=date, status="not run", reason=reason, survivors=survivors,
               partial=dict(done=len(done), total=total, **counts), **keep)
    if functions:
        rec["functions"] = functions
    return rec


def find_mutant(stage: Path, module: str, codes: dict, b: dict, cache: dict[str, str]) -> str | None:
    """The mutant of this run that is baseline survivor ``b`` (same function, same mutated line)."""
    names = [n for n in codes if mutant_function(n, module) == b["function"]]
    cache.update(diffs(stage, module, [n for n in names if n not in cache]))
    for name in names:
        if parse_diff(cache[name], module, stage, b["function"])[2] == b["mutated"]:
            return name
    return None


def tool_version() -> str:
    from importlib.metadata import version
    return f"mutmut {version('mutmut')}"


def machine() -> str:
    sys.path.insert(0, str(ROOT))
    from dhlearn.machine import machine_summary

    return machine_summary()


def load_average() -> str:
    try:
        return " ".join(Path("/proc/loadavg").read_text().split()[:3])
    except OSError:
        return "?"


def md_cell(s: str) -> str:
    return s.replace("|", "\\|").replace("\n", " ⏎ ")


def write_report(results: dict, run_info: dict) -> None:
    RESULTS_JSON.write_text(json.dumps(dict(last_run=run_info, modules=results), indent=1, ensure_ascii=False) + "\n")
    L = ["# Mutation testing", ""]
    L += [f"Written by `scripts/mutation.sh` ({run_info['tool']}); last run {run_info['date']} on "
          f"{run_info['machine']}, load average {run_info['load']} at start, {run_info['jobs']} mutant(s) at a time, "
          f"wall time {run_info['wall_s']:.0f} s for {', '.join(run_info['modules'])}.", ""]
    L += ["Each module's mutants run only against the test files listed (and, within those, only the tests "
          "that call the mutated function). Score = (killed + timed out) / tried; a mutant in a function that none of the module's tests calls ('no tests') counts as not caught. "
          "mutmut mutates code inside functions and methods; module-level constants are not mutated.", ""]
    L += ["| module | tests | tried | killed | survived | timed out | no tests | score | wall s | date |",
          "|---|---|---|---|---|---|---|---|---|---|"]
    for module in sorted(results):
        r = results[module]
        if r["status"] != "run":
            L.append(f"| {module} | — | — | — | — | — | — | {r['status']}: {md_cell(r['reason'])} | — | {r['date']} |")
            continue
        tests = ", ".join(Path(t).name for t in r["tests"])
        label = module + (f" ({', '.join(r['functions'])})" if r.get("functions") else "")
        L.append(f"| {label} | {tests} | {r['tried']} | {r['killed']} | {r['survived']} | {r['timeout']} | "
                 f"{r['no_tests']} | {r['score']:.1f} % | {r['wall_s']:.0f} | {r['date']} |")
    L += ["", "## Mutants not killed", ""]
    L += ["Each with the reason it is equivalent (from `scripts/mutation_notes.toml` and `scripts/mutation_notes.d/`); "
          "**UNEXPLAINED** marks one still to be killed or explained.", ""]
    any_left = False
    for module in sorted(results):
        r = results[module]
        for s in r.get("survivors", []):
            any_left = True
            where = f"{module}:{s['line']}" if s["line"] else module
            why = s.get("why", "**UNEXPLAINED**")
            L.append(f"- `{where}` ({s['function']}, {s['kind'].replace('_', ' ')}): `{md_cell(s['original'])}` → "
                     f"`{md_cell(s['mutated'])}` — {why}")
    if not any_left:
        L.append("None.")
    L += ["", "## Survivors of the first run, killed since", "",
          "The mutants that survived (or that no test reached in) each module's first recorded run, with the "
          "test files of that run, and the test that kills each now (the first to fail with that mutant active).", ""]
    any_killed = False
    for module in sorted(results):
        killed = results[module].get("baseline_killed", [])
        if not killed:
            continue
        any_killed = True
        first = ", ".join(Path(t).name for t in results[module].get("baseline_tests", []))
        L.append(f"{module} (first run against {first}):")
        L.append("")
        for b in killed:
            where = f"{module}:{b['line']}" if b["line"] else module
            L.append(f"- `{where}` ({b['function']}): `{md_cell(b['original'])}` → `{md_cell(b['mutated'])}` — "
                     f"killed by `{b['killed_by']}`")
        L.append("")
    if not any_killed:
        L.append("None yet.")
    RESULTS_MD.write_text("\n".join(L) + "\n")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="scripts/mutation.sh",
        description="Mutation testing (mutmut) of the modules in scripts/mutation_targets.txt, "
        "each against its own test files; writes benchmarks/results/mutation.{md,json}.",
    )
    ap.add_argument("modules", nargs="*", help="module paths to run (default: every listed module)")
    ap.add_argument("--jobs", type=int, default=int(os.environ.get("MUTATION_JOBS", "2")),
                    help="mutants run at a time (default 2, or $MUTATION_JOBS)")
    ap.add_argument("--reset-baseline", action="store_true",
                    help="forget the recorded first-run survivors of the modules run")
    ap.add_argument("--report-only", action="store_true",
                    help="run nothing: re-read the notes (scripts/mutation_notes.toml, scripts/mutation_notes.d/) and rewrite the report from mutation.json")
    ap.add_argument("--not-run", metavar="REASON",
                    help="run nothing: record the modules named as not run, for REASON (e.g. not landed yet)")
    ap.add_argument("--keep", action="store_true", help="keep .mutation/<module>/ after the run (for `mutmut show`)")
    ap.add_argument("--record-partial", action="store_true",
                    help="run nothing: record the named modules' interrupted runs (stages kept under .mutation/)")
    ap.add_argument("--no-killer-names", action="store_true",
                    help="do not look up which test kills each first-run survivor (one pytest run per mutant)")
    args = ap.parse_args(argv)

    targets = read_targets()
    chosen = args.modules or list(targets)
    unknown = [m for m in chosen if m not in targets]
    if unknown:
        ap.error(f"not in {TARGETS.relative_to(ROOT)}: {', '.join(unknown)} (known: {', '.join(targets)})")
    notes = read_notes()

    stored = json.loads(RESULTS_JSON.read_text()) if RESULTS_JSON.exists() else {"modules": {}}
    old = stored["modules"]
    if args.report_only:
        for module, r in old.items():
            for entry in r.get("survivors", []):
                annotate(entry, module, notes)
        write_report(old, stored["last_run"])
        print(f"mutation: rewrote {RESULTS_MD.relative_to(ROOT)}")
        return 0
    if args.record_partial:
        for module in chosen:
            old[module] = record_partial(module, targets[module][1], notes, old.get(module))
            print(f"mutation: {module}: {old[module]['reason']}")
        write_report(old, stored["last_run"])
        return 0
    if args.not_run:
        date = _dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC")
        for module in chosen:
            keep = {k: v for k, v in old.get(module, {}).items() if k in ("baseline_survivors", "baseline_tests")}
            old[module] = dict(module=module, date=date, status="not run", reason=args.not_run, **keep)
        write_report(old, stored["last_run"])
        print(f"mutation: recorded {', '.join(chosen)} as not run")
        return 0
    run_info = dict(date=_dt.datetime.now(_dt.timezone.utc).strftime("%Y-%m-%d %H:%M UTC"), tool=tool_version(),
                    machine=machine(), load=load_average(), jobs=args.jobs, modules=chosen)
    t0 = time.monotonic()
    for module in chosen:
        prev = None if args.reset_baseline else old.get(module)
        r = run_module(module, *targets[module], args.jobs, prev, notes, name_killers=not args.no_killer_names)
        if targets[module][1]:
            r["functions"] = targets[module][1]
        if r["status"] == "run":
            print(f"mutation: {module}: {r['tried']} tried, {r['killed']} killed, {r['survived']} survived, "
                  f"{r['timeout']} timed out, {r['no_tests']} without tests: {r['score']:.1f} % in {r['wall_s']:.0f} s")
            for s in r["survivors"]:
                tag = "" if "why" in s else "  UNEXPLAINED"
                print(f"    {s['kind']}: {module}:{s['line']} {s['function']}: {s['original']!r} -> {s['mutated']!r}{tag}")
        else:
            print(f"mutation: {module}: {r['status']}: {r['reason']}")
            if r.get("log_tail"):
                print(r["log_tail"])
        old[module] = r
        if not args.keep and r["status"] == "run":
            shutil.rmtree(STAGE / module.removesuffix(".py").replace("/", "."), ignore_errors=True)
        run_info["wall_s"] = time.monotonic() - t0
        run_info["modules"] = chosen[: chosen.index(module) + 1]  # the header names what has run so far
        write_report(old, run_info)
    print(f"mutation: wrote {RESULTS_MD.relative_to(ROOT)} ({time.monotonic() - t0:.0f} s)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
