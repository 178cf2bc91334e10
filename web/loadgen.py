"""Close the loop over Zenoh without PX4: a simulated plant takes each plan's first control and
puts its next state on `graphmpc/@v1/<instance>/state` at a fixed rate, so a service publishes
plans for the dashboard to show (and for measuring what the dashboard costs the solver). A model
without a simulated plant (any `type: expression` model: a rover, a cart-pole) follows the plan
instead: its next state is the plan's own prediction, as if the model were exact.

    python -m web.loadgen --connect tcp/127.0.0.1:7447 --instance circle --rate 50 --seconds 20
"""

from __future__ import annotations

import argparse
import statistics
import sys
import threading
import time

import zenoh

from schemas.load import parse_problem
from schemas.messages import Plan, ProblemInfo, StateUpdate
from schemas.problem import Problem
from service.sim.plant import AttitudePlant, QuadrotorPlant, UniversalPlant, make_plant
from web.feed import PREFIX, client_config


def hover_controls(problem: Problem) -> dict[str, list[float]]:
    model = problem.model
    if model.type == "quadrotor":
        return {"omega": [0.0, 0.0, 0.0], "thrust": [model.mass * model.gravity]}
    if model.type == "universal":
        return {"omega": [0.0, 0.0, 0.0], "acc": [0.0, 0.0, model.gravity]}
    return {"torque": [0.0, 0.0, 0.0]}


class PlanFollower:
    """The plant of a model the simulator does not know: moves along the plan's prediction from
    x_0 towards x_1 by dt / horizon.dt (wire numbers; quaternions renormalised)."""

    def __init__(self, problem: Problem):
        self.problem = problem
        self.x = {c: [float(v) for v in vs] for c, vs in problem.initial_state.items()}

    def step(self, plan: Plan | None, dt: float) -> None:
        if plan is None or plan.status == "diverged" or len(plan.states) < 2:
            return
        f = min(dt / self.problem.horizon.dt, 1.0)
        a, b = plan.states[0], plan.states[1]
        for c, man in self.problem.state.items():
            if c not in a or c not in b or c not in self.x:
                continue
            x = [xi + f * (bi - ai) for xi, ai, bi in zip(self.x[c], a[c], b[c], strict=False)]
            if man in ("SO3", "SE3"):
                n = sum(q * q for q in x[:4]) ** 0.5 or 1.0
                x[:4] = [q / n for q in x[:4]]
            self.x[c] = x

    def state(self) -> dict[str, list[float]]:
        return {c: list(v) for c, v in self.x.items()}


def step_plant(plant, u: dict[str, list[float]], dt: float) -> None:
    if isinstance(plant, QuadrotorPlant):
        plant.step(u["omega"], u["thrust"][0], dt)
    elif isinstance(plant, UniversalPlant):
        plant.step(u["omega"], u["acc"], dt)
    elif isinstance(plant, AttitudePlant):
        plant.step(u["torque"], dt)


class StateStreamer:
    """A bounded closed loop: `rate` Hz for at most `seconds`, then it stops by itself."""

    def __init__(
        self,
        connect: str,
        instance: str,
        rate: float = 50.0,
        seconds: float = 60.0,
        session: zenoh.Session | None = None,
    ):
        self.instance = instance
        self.rate = rate
        self.seconds = seconds
        self._own = session is None
        self._session = session or zenoh.open(client_config(connect))
        self._lock = threading.Lock()
        self._plan: Plan | None = None
        self.solve_ms: list[float] = []
        self.sent = 0
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self._sub = self._session.declare_subscriber(f"{PREFIX}/{instance}/plan", self._on_plan)
        self.problem = self._fetch_problem()
        try:
            self.plant = make_plant(self.problem)
        except TypeError:  # no simulator for this model: follow the plan
            self.plant = PlanFollower(self.problem)

    def _fetch_problem(self, timeout: float = 30.0) -> Problem:
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            for reply in self._session.get(f"{PREFIX}/{self.instance}/problem", timeout=2.0):
                if reply.ok is not None:
                    info = ProblemInfo.model_validate_json(reply.ok.payload.to_bytes())
                    return parse_problem(info.yaml, f"{self.instance}/problem")
            time.sleep(0.2)
        raise TimeoutError(f"no answer on {PREFIX}/{self.instance}/problem in {timeout} s")

    def _on_plan(self, sample: zenoh.Sample) -> None:
        plan = Plan.model_validate_json(sample.payload.to_bytes())
        with self._lock:
            self._plan = plan
            self.solve_ms.append(plan.solve_ms)

    def start(self) -> StateStreamer:
        self._thread = threading.Thread(target=self._run, name="state-streamer", daemon=True)
        self._thread.start()
        return self

    def _run(self) -> None:
        dt = 1.0 / self.rate
        hover = None if isinstance(self.plant, PlanFollower) else hover_controls(self.problem)
        key = f"{PREFIX}/{self.instance}/state"
        t0 = time.monotonic()
        n = 0
        while not self._stop.is_set() and time.monotonic() - t0 < self.seconds:
            with self._lock:
                plan = self._plan
            if isinstance(self.plant, PlanFollower):
                self.plant.step(plan, dt)
            else:
                ok = plan is not None and plan.status != "diverged" and plan.controls
                step_plant(self.plant, plan.controls[0] if ok else hover, dt)
            msg = StateUpdate(state=self.plant.state(), t=n * dt, seq=n)
            self._session.put(key, msg.model_dump_json(), encoding="application/json")
            n += 1
            self.sent = n
            self._stop.wait(max(0.0, t0 + n * dt - time.monotonic()))

    def wait(self) -> None:
        if self._thread is not None:
            self._thread.join()

    def close(self) -> None:
        self._stop.set()
        self.wait()
        self._sub.undeclare()
        if self._own:
            self._session.close()

    def summary(self) -> dict[str, float]:
        with self._lock:
            ms = sorted(self.solve_ms)
        if not ms:
            return {"plans": 0, "sent": self.sent}
        return {
            "sent": self.sent,
            "plans": len(ms),
            "solve_ms_mean": statistics.fmean(ms),
            "solve_ms_p50": ms[len(ms) // 2],
            "solve_ms_p95": ms[int(0.95 * (len(ms) - 1))],
        }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m web.loadgen", description=__doc__.split("\n\n")[0])
    p.add_argument("--connect", default="tcp/127.0.0.1:7447")
    p.add_argument("--instance", default="circle")
    p.add_argument("--rate", type=float, default=50.0, help="state updates per second")
    p.add_argument("--seconds", type=float, default=20.0)
    args = p.parse_args(argv)
    streamer = StateStreamer(args.connect, args.instance, args.rate, args.seconds).start()
    try:
        streamer.wait()
    except KeyboardInterrupt:
        pass
    finally:
        streamer.close()
    print(
        " ".join(
            f"{k}={v:.3f}" if isinstance(v, float) else f"{k}={v}"
            for k, v in streamer.summary().items()
        )
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
