"""Normals on reflectance the fit does not assume: every material of dome.sim.brdf.SUITE (GGX and Beckmann metals,
brushed Ward, varnish over bronze, Oren-Nayar clay, plaster) rendered by the synthetic generator on three shapes
(the coin relief, a spherical cap, a stepped relief; 64 near lamps, cast shadows, shot and read noise, clipping at
full scale), fitted with every selection rule — adaptive (the default), cumulative (the paper's band 0.1-0.2), rank
(the 10-40 % ranks of each pixel's lit samples, no iteration), all (plain least squares) — and scored against the
true normals over the object (mean and median angular error, degrees).
Last line: accuracy materials=N adaptive_mean_deg= best_plain_mean_deg= worst_deg= (means over the materials of
each material's mean over its shapes; best plain: per material the best of cumulative, rank, all; worst: the
adaptive rule's worst material).
With --scheduler tcp://HOST:PORT every fit is a task on that Dask cluster (dome.fit.batch; the workers must see
build/bench/accuracy under the same path).
Usage: python bench/accuracy.py [--size 160x120] [--materials N] [--scheduler tcp://HOST:PORT]"""
import argparse
import re
import shutil
import statistics
import sys
import tempfile
import time
from pathlib import Path

from dome import stack as st
from dome.fit import FitParams
from dome.fit.params import PLAIN_RULES, RULES
from dome.fit.pipeline import fit_stack
from dome.fit.report import truth_errors
from dome.sim import synth
from dome.sim.brdf import SUITE

ROOT = Path(__file__).resolve().parent.parent
SHAPES = {"relief": synth.Relief, "sphere": synth.CapRelief, "stepped": synth.SteppedRelief}


def rendered(material, shape: str, size: tuple[int, int]) -> st.Stack:
    slug = re.sub(r"[^a-z0-9]+", "-", f"{material.name}-{shape}-{size[0]}x{size[1]}".lower())
    path = ROOT / "build/bench/accuracy" / slug
    if not (path / "stack.json").exists():
        scene = synth.Scene(camera=synth.CameraModel(width=size[0], height=size[1], field_mm=64.0),
                            relief=SHAPES[shape](), lobe=synth.Lobe(kind="brdf", material=material), seed=11)
        synth.generate(path, scene, name=slug)
    return st.open_stack(path)


def score(stack: st.Stack, rule: str) -> dict:
    with tempfile.TemporaryDirectory(prefix="dome-acc-") as out:
        fit_stack(stack, out, FitParams.from_dict(dict(RULES[rule], write_visibility=False)))
        return truth_errors(Path(out))["normals"]


def on_cluster(address: str, stacks: dict) -> dict:
    """Every (material, shape) stack fitted with every rule as tasks on the Dask cluster at `address`; returns
    {(material, shape, rule): truth_errors normals}."""
    from dome.fit.batch import FitTask, connect, fit_many

    out_root = Path(tempfile.mkdtemp(prefix="dome-acc-", dir=ROOT / "build/bench"))
    keys, tasks = [], []
    for (material, shape), stack in stacks.items():
        for rule in RULES:
            keys.append((material, shape, rule))
            tasks.append(FitTask(str(stack.root), str(out_root / f"{stack.root.name}-{rule}"),
                                 tuple(dict(RULES[rule], write_visibility=False).items())))
    with connect(address) as client:
        outcomes = fit_many(client, tasks, report=False, check_lamps=False)
    failed = [o for o in outcomes if not o.ok]
    if failed:
        sys.exit(f"{len(failed)} fits failed on the cluster, the first: {failed[0].source}: {failed[0].error}")
    try:
        return {k: truth_errors(Path(o.out))["normals"] for k, o in zip(keys, outcomes)}
    finally:
        shutil.rmtree(out_root, ignore_errors=True)


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--size", default="160x120")
    ap.add_argument("--materials", type=int, default=len(SUITE), help="only the first N materials")
    ap.add_argument("--scheduler", help="fit on this Dask cluster (tcp://HOST:PORT)")
    a = ap.parse_args()
    size = tuple(int(v) for v in a.size.split("x"))
    t0 = time.perf_counter()
    stacks = {(m.name, shape): rendered(m, shape, size) for m in SUITE[:a.materials] for shape in SHAPES}
    remote = on_cluster(a.scheduler, stacks) if a.scheduler else {}
    table = {}                                        # material -> rule -> [(mean, median) per shape]
    for material in SUITE[:a.materials]:
        for shape in SHAPES:
            stack = stacks[material.name, shape]
            for rule in RULES:
                e = remote[material.name, shape, rule] if remote else score(stack, rule)
                table.setdefault(material.name, {}).setdefault(rule, []).append((e["mean"], e["median"]))
            print(f"  {material.name} on the {shape}: " + ", ".join(
                f"{rule} {table[material.name][rule][-1][0]:.2f}°" for rule in RULES), file=sys.stderr, flush=True)
    width = max(len(m) for m in table) + 2
    print(f"{'material':<{width}}" + "".join(f"{r + ' mean/median':>26}" for r in RULES))
    means = {}
    for name, rules in table.items():
        means[name] = {r: statistics.mean(v[0] for v in rows) for r, rows in rules.items()}
        medians = {r: statistics.mean(v[1] for v in rows) for r, rows in rules.items()}
        print(f"{name:<{width}}" + "".join(f"{means[name][r]:>17.2f}° / {medians[r]:.2f}°" for r in RULES))
    adaptive = [m["adaptive"] for m in means.values()]
    best_plain = [min(m[r] for r in PLAIN_RULES) for m in means.values()]
    worse = [(n, m["adaptive"] - min(m[r] for r in PLAIN_RULES)) for n, m in means.items()]
    print(f"({len(table)} materials x {len(SHAPES)} shapes x {len(RULES)} rules in {time.perf_counter() - t0:.0f} s, "
          f"{size[0]}x{size[1]}; adaptive worse than the best plain rule by more than 0.2° on: "
          + (", ".join(f"{n} (+{d:.2f}°)" for n, d in worse if d > 0.2) or "none") + ")")
    print(f"accuracy materials={len(table)} adaptive_mean_deg={statistics.mean(adaptive):.2f} "
          f"best_plain_mean_deg={statistics.mean(best_plain):.2f} worst_deg={max(adaptive):.2f}")


if __name__ == "__main__":
    main()
