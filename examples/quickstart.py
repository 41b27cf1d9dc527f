"""tubempc in a Python script: build a scenario, design its tubes, simulate it, plot it, with a model of one's own.

    python examples/quickstart.py [OUT_DIR]      (a few seconds; figures go to OUT_DIR, default out/quickstart)

The same in a notebook: examples/quickstart.ipynb. The API manual: docs/api.md.
"""
import sys
from pathlib import Path

import casadi as ca

import tubempc


def drifting_integrator(x, u, params):
    """A custom model, f(x, u) of CasADi operations: a damped integrator pushed by a drift that grows with x."""
    return -params["a"] * x + u + 0.05 * ca.sin(x)


drifting_integrator.params = {"a": 0.5}  # the parameters it accepts, with their defaults


SCENARIO = {
    "name": "quickstart",
    "problem": {"workspace": [[-5.0, 5.0], [-5.0, 5.0]], "delta": 0.1, "horizon": 1.0, "duration": 2.0,
                "epsilon": 0.01, "feedback_rate": 5},
    "defaults": {"radius": 0.5, "sensing_range": 4.0, "model": drifting_integrator,
                 "input_box": [[-2.0, 2.0], [-2.0, 2.0]], "Q": 1.0, "R": 0.5,
                 "disturbance": {"name": "sinusoid", "amplitude": [0.05, 0.05], "frequency": [1.0, 2.0]}},
    "agent": [{"id": 1, "x0": [-2.0, 1.0], "x_des": [0.0, 1.0]},
              {"id": 2, "x0": [-2.0, -1.0], "x_des": [0.0, -1.0], "model": {"name": drifting_integrator, "a": 0.8}}],
}


def main(out: Path) -> tubempc.Result:
    scn = tubempc.Scenario.from_dict(SCENARIO)
    d = tubempc.design(scn)
    print(d)  # the table of `tubempc design`
    assert d.certified, "the quickstart scenario is certified"
    res = tubempc.simulate(scn, out)
    print(res.text())
    for i, tr in res.trajectory.items():
        print(f"agent {i}: final state {tr.x[-1].round(3)}, max |x - x_bar| = "
              f"{abs(tr.x - tr.x_bar).max():.4f} <= z_tilde = {d.agents[i].z_tilde:.4f}")
    for name, fig in res.plot("workspace", "agent_2_tube").items():  # res.plot(): all the report's figures
        fig.savefig(out / f"{name}.png", dpi=80)
    try:
        tubempc.Scenario.from_dict({**SCENARIO, "problem": {**SCENARIO["problem"], "delta": -1}})
    except tubempc.ScenarioError as exc:
        print("a bad scenario says what is wrong:", exc)
    return res


if __name__ == "__main__":
    main(Path(sys.argv[1] if len(sys.argv) > 1 else "out/quickstart"))
