"""Event-triggered plan exchange: plan messages and bytes sent per agent per second, always vs triggered.

    .venv/bin/python bench/bench_trigger.py [--fraction 0.5] [--mode sim|run] [SCENARIO ...]

For each scenario (default scenarios/paper.toml and scenarios/chain12.toml): `tubempc design` gives the largest
admissible trigger delta_j of every agent; the triggered variant sets exchange = "triggered" and
trigger = fraction x that.  Both variants run (`sim`, or a lockstep `tubempc run` with real processes and Zenoh),
and the guarantees are recomputed from trajectory.csv (plant/report.py: tube, connectivity, workspace, inputs).
Counts are deterministic (the same in sim and in a lockstep run); bytes are the encoded messages (a run's
carry its random run_id: up to 8 bytes more per message).
"""
from __future__ import annotations

import argparse
import json
import re
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT))

from tubempc.problem.tube import design  # noqa: E402
from tubempc.plant.report import guarantees, load_run  # noqa: E402
from tubempc.problem import scenario  # noqa: E402

EXE = [sys.executable, "-m", "tubempc.cli"]
KEYS = ("plans_sent", "plan_bytes", "notices_sent", "notice_bytes")


def triggered_text(text: str, deltas: dict[int, float]) -> str:
    """The scenario file with exchange = "triggered" and trigger = delta_j in every [[agent]]."""
    text = text.replace("[problem]\n", '[problem]\nexchange = "triggered"\n', 1)
    return re.sub(r"^id = (\d+)\n", lambda m: f"{m.group(0)}trigger = {deltas[int(m.group(1))]!r}\n", text,
                  flags=re.M)


def run_one(path: Path, out: Path, mode: str) -> dict:
    cmd = EXE + [mode, str(path), "--out", str(out), "--rerun", "off"]
    r = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=900)
    if r.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed: {r.stderr.strip()}")
    s = json.loads((out / "summary.json").read_text())
    g = guarantees(load_run(out))
    secs = s["run"]["sim_time_s"] or 1.0
    agents = {int(i): {**{k: a[k] for k in KEYS}, "ok": g[int(i)]["ok"], "slack": g[int(i)]["connectivity_slack"]}
              for i, a in s["agents"].items()}
    total_bytes = sum(a["plan_bytes"] + a["notice_bytes"] for a in agents.values())
    total_msgs = sum(a["plans_sent"] + a["notices_sent"] for a in agents.values())
    return {"agents": agents, "seconds": secs, "bytes": total_bytes, "messages": total_msgs,
            "full_plans": sum(a["plans_sent"] for a in agents.values()),
            "ok": all(a["ok"] for a in agents.values()), "fallbacks": s["run"]["fallbacks"],
            "min_slack": min(a["slack"] for a in agents.values())}


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("scenarios", nargs="*", default=[str(ROOT / "scenarios" / "paper.toml"),
                                                      str(ROOT / "scenarios" / "chain12.toml")])
    ap.add_argument("--fraction", type=float, default=0.5, help="delta_j = fraction x the largest admissible")
    ap.add_argument("--mode", choices=("sim", "run"), default="sim")
    args = ap.parse_args()
    results = {}
    with tempfile.TemporaryDirectory() as tmp:
        for p in map(Path, args.scenarios):
            scn = scenario.load(p)
            dmax = design(scn).trigger_max
            deltas = {j: args.fraction * v for j, v in dmax.items()}
            trig = Path(tmp) / f"{p.stem}-triggered.toml"
            trig.write_text(triggered_text(p.read_text(), deltas))
            res = {"always": run_one(p, Path(tmp) / f"{p.stem}-a", args.mode),
                   "triggered": run_one(trig, Path(tmp) / f"{p.stem}-t", args.mode)}
            a, t = res["always"], res["triggered"]
            print(f"\n{p.name} ({args.mode}, {a['seconds']:g} s simulated; delta_j = {args.fraction:g} x max: "
                  + ", ".join(f"{j}: {v:.4g}" for j, v in deltas.items()) + ")")
            print(f"{'agent':>5} {'always msg/s':>12} {'B/s':>8} | {'trig plans/s':>12} {'notices/s':>9} {'B/s':>8}"
                  f" {'bytes saved':>11}")
            for j in sorted(a["agents"]):
                x, y = a["agents"][j], t["agents"][j]
                ab, tb = x["plan_bytes"] + x["notice_bytes"], y["plan_bytes"] + y["notice_bytes"]
                print(f"{j:>5} {x['plans_sent'] / a['seconds']:>12.1f} {ab / a['seconds']:>8.0f} | "
                      f"{y['plans_sent'] / t['seconds']:>12.1f} {y['notices_sent'] / t['seconds']:>9.1f} "
                      f"{tb / t['seconds']:>8.0f} {100 * (1 - tb / ab):>10.1f}%")
            saved = 100 * (1 - t["bytes"] / a["bytes"])
            print(f"total: always {a['messages']} plans, {a['bytes']} B; triggered {t['full_plans']} plans + "
                  f"{t['messages'] - t['full_plans']} notices, {t['bytes']} B: {saved:.1f} % fewer plan bytes; "
                  f"full plans {100 * (1 - t['full_plans'] / a['messages']):.1f} % fewer")
            print(f"guarantees from trajectory.csv (tube, connectivity, workspace, inputs): always "
                  f"{'kept' if a['ok'] else 'VIOLATED'} (min connectivity slack {a['min_slack']:.4g}), triggered "
                  f"{'kept' if t['ok'] else 'VIOLATED'} (min slack {t['min_slack']:.4g}); fallbacks "
                  f"{a['fallbacks']} / {t['fallbacks']}")
            results[p.name] = {"deltas": deltas, **res, "bytes_saved_pct": saved}
    print("\n" + json.dumps({k: {m: {kk: vv for kk, vv in v[m].items() if kk != "agents"} for m in ("always", "triggered")}
                             | {"bytes_saved_pct": v["bytes_saved_pct"]} for k, v in results.items()}))


if __name__ == "__main__":
    main()
