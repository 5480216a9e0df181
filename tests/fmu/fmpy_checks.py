"""FMPy-driven checks of the mbmpc FMUs, called by tests/fmu_fmpy.rs (each subcommand
prints one JSON object on stdout). Also the FMPy example of docs/fmi.md:

    python3 tests/fmu/fmpy_checks.py cosim plant.fmu controller.fmu --steps 100

Masters: FMPy's FMU2Slave / FMU3Slave, Gauss-Seidel lock-step at the control period
(plant outputs -> controller, controller doStep, controller outputs -> plant, plant
doStep), the order that matches the LCM lock-step protocol.
"""

import argparse
import ctypes
import json
import os
import shutil
import struct
import tempfile

import numpy as np
from fmpy import extract, read_model_description, simulate_fmu
from fmpy.fmi2 import FMU2Slave
from fmpy.fmi3 import FMU3Slave
from fmpy.validation import validate_fmu

LOG = []


def log2(env, name, status, category, message):
    LOG.append((status, category.decode(), message.decode()))


def log3(env, status, category, message):
    LOG.append((status, category.decode(), message.decode()))


class Fmu:
    """One instance of an FMU, version-independent for the calls used here."""

    def __init__(self, path, name, unzipdir=None):
        self.md = read_model_description(path)
        self.v3 = self.md.fmiVersion.startswith("3")
        if unzipdir is None:
            unzipdir = tempfile.mkdtemp(prefix="mbmpc fmu ")  # a space: percent-encoding
        self.dir = extract(path, unzipdir=unzipdir)
        self.vr = {v.name: v.valueReference for v in self.md.modelVariables}
        cls = FMU3Slave if self.v3 else FMU2Slave
        self.f = cls(
            guid=self.md.guid,
            unzipDirectory=self.dir,
            modelIdentifier=self.md.coSimulation.modelIdentifier,
            instanceName=name,
        )

    def instantiate(self):
        if self.v3:
            self.f.instantiate(logMessage=log3)
        else:
            from fmpy.fmi2 import (fmi2CallbackFunctions, fmi2CallbackLoggerTYPE,
                                   fmi2CallbackAllocateMemoryTYPE, fmi2CallbackFreeMemoryTYPE,
                                   fmi2StepFinishedTYPE)
            cb = fmi2CallbackFunctions()
            cb.logger = fmi2CallbackLoggerTYPE(log2)
            cb.allocateMemory = fmi2CallbackAllocateMemoryTYPE(lambda n, s: None)
            cb.freeMemory = fmi2CallbackFreeMemoryTYPE(lambda p: None)
            cb.stepFinished = fmi2StepFinishedTYPE()
            self.callbacks = cb
            self.f.instantiate(callbacks=cb, loggingOn=False)

    def init(self, params=None, t0=0.0):
        params = params or {}
        if self.v3:
            self.f.enterInitializationMode(startTime=t0)
        else:
            self.f.setupExperiment(startTime=t0)
            self.f.enterInitializationMode()
        for k, val in params.items():
            self.set(k, val)
        self.f.exitInitializationMode()

    def set(self, name, val):
        vr = [self.vr[name]]
        if isinstance(val, bool):
            self.f.setBoolean(vr, [val])
        elif isinstance(val, int):
            (self.f.setInt32 if self.v3 else self.f.setInteger)(vr, [val])
        elif isinstance(val, str):
            self.f.setString(vr, [val])
        else:
            (self.f.setFloat64 if self.v3 else self.f.setReal)(vr, [float(val)])

    def get(self, names):
        vrs = [self.vr[n] for n in names]
        return list((self.f.getFloat64 if self.v3 else self.f.getReal)(vrs))

    def put(self, names, vals):
        vrs = [self.vr[n] for n in names]
        (self.f.setFloat64 if self.v3 else self.f.setReal)(vrs, [float(v) for v in vals])

    def step(self, t, h):
        self.f.doStep(currentCommunicationPoint=t, communicationStepSize=h)

    def free(self):
        try:
            self.f.terminate()
        except Exception:
            pass
        self.f.freeInstance()
        shutil.rmtree(self.dir, ignore_errors=True)


def bits(x):
    """The IEEE-754 bits of a double, so that the Rust side compares exactly."""
    return struct.unpack("<Q", struct.pack("<d", x))[0]


def names(md, causality):
    return [v.name for v in md.modelVariables if v.causality == causality]


def cosim(args):
    plant = Fmu(args.plant, "plant")
    ctl = Fmu(args.controller, "controller")
    xs = names(plant.md, "output")
    us = names(ctl.md, "output")
    us = [u for u in us if u.startswith("u_")]
    period = float(plant.md.defaultExperiment.stepSize)
    plant.instantiate()
    ctl.instantiate()
    plant.init({"seed": args.seed})
    ctl_params = {"seed": args.seed}
    if args.lcm_url:
        ctl_params["lcm_url"] = args.lcm_url
    ctl.init(ctl_params)
    states, actions, costs = [], [], []
    t = 0.0
    balanced = True
    for k in range(args.steps):
        x = plant.get(xs)
        states.append(x)
        ctl.put(xs, x)
        ctl.step(t, period)
        u = ctl.get(us)
        actions.append(u)
        costs.append(ctl.get(["predicted_cost"])[0])
        plant.put(us, u)
        plant.step(t, period)
        t += period
        if "q_hinge" in xs and abs(x[xs.index("q_hinge")]) > 0.2:
            balanced = False
    states.append(plant.get(xs))
    theta = [s[xs.index("q_hinge")] for s in states] if "q_hinge" in xs else []
    plant.free()
    ctl.free()
    print(json.dumps({
        "states": states, "actions": actions, "predicted_cost": costs,
        "action_bits": [[bits(v) for v in a] for a in actions],
        "state_bits": [[bits(v) for v in x] for x in states],
        "balanced": balanced, "max_abs_theta": max(abs(v) for v in theta) if theta else None,
        "state_names": xs, "action_names": us,
    }))


def validate(args):
    print(json.dumps({p: validate_fmu(p) for p in args.fmus}))


def replay(args):
    """simulate_fmu on the controller with the states of one recorded episode of an
    `mbmpc run` (its dataset.csv) as the input signal, at h = T; prints the FMU's actions
    beside the recorded ones (as bits)."""
    import csv
    md = read_model_description(args.controller)
    xs = names(md, "input")
    period = float(md.defaultExperiment.stepSize)
    with open(args.dataset) as fh:
        rows = [r for r in csv.DictReader(fh)
                if int(r["iteration"]) == args.iteration and int(r["episode"]) == args.episode]
    rows.sort(key=lambda r: int(r["step"]))
    n = len(rows)
    sig = np.zeros(n, dtype=[("time", np.float64)] + [(x, np.float64) for x in xs])
    sig["time"] = np.arange(n) * period
    for x in xs:
        sig[x] = [float(r[x]) for r in rows]
    u_name = [v for v in names(md, "output") if v.startswith("u_")][0]
    res = simulate_fmu(args.controller, input=sig, stop_time=(n - 1) * period + period / 2,
                       step_size=period, output_interval=period, output=[u_name],
                       start_values={"episode_seed": args.episode_seed})
    # res[k] is after the step from t_k: the action computed from the state at t_k is
    # the output at t_{k+1}.
    fmu_u = [float(v) for v in res[u_name][1:]]
    recorded = [float(r[u_name]) for r in rows]
    print(json.dumps({"n": n, "fmu_bits": [bits(v) for v in fmu_u],
                      "recorded_bits": [bits(v) for v in recorded[:len(fmu_u)]],
                      "fmu": fmu_u[:5], "recorded": recorded[:5]}))


def simulate(args):
    md = read_model_description(args.controller)
    xs = names(md, "input")
    period = float(md.defaultExperiment.stepSize)
    t = np.arange(0.0, 0.2 + 1e-9, period / 2)
    # A recorded-like input: a small pole swing and a drifting cart.
    sig = np.zeros(len(t), dtype=[("time", np.float64)] + [(n, np.float64) for n in xs])
    sig["time"] = t
    for n in xs:
        if n == "q_hinge":
            sig[n] = 0.05 * np.sin(20 * t)
        elif n == "q_slider":
            sig[n] = 0.1 * t
    res = simulate_fmu(args.controller, input=sig, stop_time=0.2, output_interval=period / 2,
                       step_size=period / 2, output=[n for n in names(md, "output")])
    u = [float(v) for v in res[[n for n in names(md, "output") if n.startswith("u_")][0]]]
    print(json.dumps({"time": [float(v) for v in res["time"]], "u": u}))


def two_plants(args):
    a = Fmu(args.plant, "a")
    b = Fmu(args.plant, "b")
    xs = names(a.md, "output")
    us = [n for n in names(a.md, "input")]
    period = float(a.md.defaultExperiment.stepSize)
    for f in (a, b):
        f.instantiate()
        f.init({"seed": 3})
    same, diverged_at = True, None
    t = 0.0
    for k in range(20):
        ua = [5.0] * len(us)
        ub = [5.0] * len(us) if k < 10 else [-5.0] * len(us)
        a.put(us, ua)
        b.put(us, ub)
        a.step(t, period)
        b.step(t, period)
        t += period
        xa, xb = a.get(xs), b.get(xs)
        if k < 10 and xa != xb:
            same = False
        if k >= 10 and xa != xb and diverged_at is None:
            diverged_at = k
    a.free()
    b.free()
    print(json.dumps({"identical_while_inputs_equal": same, "diverged_at": diverged_at}))


def run_plant(f, xs, us, t, n, period):
    out = []
    for k in range(n):
        f.put(us, [3.0 * np.sin(0.3 * (t / period))] * len(us))
        f.step(t, period)
        t += period
        out.append(f.get(xs))
    return out, t


def save(args):
    f = Fmu(args.plant, "saver")
    xs, us = names(f.md, "output"), names(f.md, "input")
    period = float(f.md.defaultExperiment.stepSize)
    f.instantiate()
    f.init({"seed": 5})
    _, t = run_plant(f, xs, us, 0.0, 10, period)
    st = f.f.getFMUState() if f.v3 else f.f.getFMUstate()
    blob = f.f.serializeFMUState(st) if f.v3 else f.f.serializeFMUstate(st)
    with open(args.state, "wb") as fh:
        fh.write(bytes(blob))
    after, _ = run_plant(f, xs, us, t, 10, period)
    # Roll back in the same process too.
    (f.f.setFMUState if f.v3 else f.f.setFMUstate)(st)
    again, _ = run_plant(f, xs, us, t, 10, period)
    f.free()
    print(json.dumps({"t": repr(t), "after": after, "rollback_same": again == after,
                      "after_bits": [[bits(v) for v in x] for x in after]}))


def restore(args):
    f = Fmu(args.plant, "restorer")
    xs, us = names(f.md, "output"), names(f.md, "input")
    period = float(f.md.defaultExperiment.stepSize)
    f.instantiate()
    f.init({"seed": 0})
    with open(args.state, "rb") as fh:
        blob = fh.read()
    if f.v3:
        from fmpy.fmi3 import fmi3FMUState
        st = fmi3FMUState()
        f.f.deserializeFMUState(blob, st)
    else:
        st = f.f.deSerializeFMUstate(blob)
    (f.f.setFMUState if f.v3 else f.f.setFMUstate)(st)
    after, _ = run_plant(f, xs, us, args.t, 10, period)
    f.free()
    print(json.dumps({"after": after, "after_bits": [[bits(v) for v in x] for x in after]}))


def errors(args):
    """Calls out of order: each must return an error status (FMPy raises) and log."""
    f = Fmu(args.fmu, "errors")
    f.instantiate()
    results = {}

    def attempt(label, fn):
        try:
            fn()
            results[label] = "ok"
        except Exception as e:
            results[label] = "error: %s" % e

    xs = names(f.md, "output")
    attempt("doStep_before_init", lambda: f.step(0.0, 0.02))
    attempt("get_before_init", lambda: f.get(xs[:1]))
    attempt("exit_before_enter", lambda: f.f.exitInitializationMode())
    f.init({})
    attempt("set_output", lambda: f.put(xs[:1], [1.0]))
    attempt("set_parameter_in_step_mode", lambda: f.set("seed", 1))
    attempt("wrong_time", lambda: f.step(1.0, 0.02))
    attempt("negative_step", lambda: f.step(0.0, -1.0))
    attempt("good_step", lambda: f.step(0.0, 0.02))
    attempt("get_after_errors", lambda: f.get(xs[:1]))
    f.free()
    print(json.dumps({"results": results, "log": LOG}))


def null_resource(args):
    """FMI 3.0 instantiation with a NULL resourcePath."""
    md = read_model_description(args.fmu)
    d = extract(args.fmu)
    f = FMU3Slave(guid=md.guid, unzipDirectory=d,
                  modelIdentifier=md.coSimulation.modelIdentifier, instanceName="null")
    from fmpy.fmi3 import fmi3LogMessageCallback, fmi3IntermediateUpdateCallback, fmi3InstanceEnvironment
    cb = fmi3LogMessageCallback(log3)
    iu = fmi3IntermediateUpdateCallback()
    req = (ctypes.c_uint32 * 0)()
    f.component = f.fmi3InstantiateCoSimulation(
        b"null", md.guid.encode(), None, False, False, False, False, req, 0,
        fmi3InstanceEnvironment(), cb, iu)
    ok = bool(f.component)
    if ok:
        f.enterInitializationMode()
        f.exitInitializationMode()
        f.doStep(0.0, float(md.defaultExperiment.stepSize))
        f.terminate()
        f.freeInstance()
    print(json.dumps({"instantiated": ok, "log": LOG}))


def bench(args):
    """Wall-clock cost of one doStep at the control period (FMPy's ctypes call included)."""
    import time
    f = Fmu(args.fmu, "bench")
    period = float(f.md.defaultExperiment.stepSize)
    ins = names(f.md, "input")
    f.instantiate()
    f.init({})
    t = 0.0
    for _ in range(20):  # warm-up
        f.put(ins, [0.01] * len(ins))
        f.step(t, period)
        t += period
    in_step = 0.0
    started = time.perf_counter()
    for _ in range(args.n):
        f.put(ins, [0.01] * len(ins))
        t0 = time.perf_counter()
        f.step(t, period)
        in_step += time.perf_counter() - t0
        t += period
    per = (time.perf_counter() - started) / args.n
    # The cost of a call through FMPy's ctypes wrapper that does nothing in the FMU.
    t0 = time.perf_counter()
    for _ in range(args.n):
        f.get(["time"])
    call = (time.perf_counter() - t0) / args.n
    out = {"fmu": args.fmu, "steps": args.n, "us_per_doStep": in_step / args.n * 1e6,
           "us_per_set_and_doStep": per * 1e6, "us_per_getReal_call": call * 1e6}
    if "compute_time" in f.vr:
        out["planner_us"] = f.get(["compute_time"])[0] * 1e6
    f.free()
    print(json.dumps(out))


SSD = """<?xml version="1.0" encoding="UTF-8"?>
<ssd:SystemStructureDescription xmlns:ssc="http://ssp-standard.org/SSP1/SystemStructureCommon"
    xmlns:ssd="http://ssp-standard.org/SSP1/SystemStructureDescription" version="1.0" name="cartpole">
  <ssd:System name="loop">
    <ssd:Elements>
      <ssd:Component name="plant" source="resources/plant.fmu" type="application/x-fmu-sharedlibrary">
        <ssd:Connectors>
{plant}
        </ssd:Connectors>
      </ssd:Component>
      <ssd:Component name="controller" source="resources/controller.fmu" type="application/x-fmu-sharedlibrary">
        <ssd:Connectors>
{ctl}
        </ssd:Connectors>
      </ssd:Component>
    </ssd:Elements>
    <ssd:Connections>
{conns}
    </ssd:Connections>
  </ssd:System>
</ssd:SystemStructureDescription>
"""


def ssp(args):
    """The same loop as an SSP under FMPy's simulate_ssp (FMI 2.0; Jacobi: every component
    steps on the outputs of the previous step, so the plant applies each action one
    control period late)."""
    import zipfile
    from fmpy.ssp.simulation import simulate_ssp
    md = read_model_description(args.plant)
    xs = names(md, "output")
    us = names(md, "input")
    conn = lambda n, kind: '          <ssd:Connector name="%s" kind="%s"><ssc:Real/></ssd:Connector>' % (n, kind)
    plant = "\n".join([conn(u, "input") for u in us] + [conn(x, "output") for x in xs])
    ctl = "\n".join([conn(x, "input") for x in xs] + [conn(u, "output") for u in us])
    line = '      <ssd:Connection startElement="%s" startConnector="%s" endElement="%s" endConnector="%s"/>'
    conns = "\n".join([line % ("plant", x, "controller", x) for x in xs] +
                      [line % ("controller", u, "plant", u) for u in us])
    path = os.path.join(tempfile.mkdtemp(), "cartpole.ssp")
    with zipfile.ZipFile(path, "w") as z:
        z.writestr("SystemStructure.ssd", SSD.format(plant=plant, ctl=ctl, conns=conns))
        z.write(args.plant, "resources/plant.fmu")
        z.write(args.controller, "resources/controller.fmu")
    period = float(md.defaultExperiment.stepSize)
    res = simulate_ssp(path, stop_time=args.steps * period - 1e-9, step_size=period)
    key = [n for n in res.dtype.names if n.endswith("plant.q_hinge")][0]
    theta = [float(v) for v in res[key]]
    shutil.rmtree(os.path.dirname(path), ignore_errors=True)
    print(json.dumps({"steps": len(theta), "max_abs_theta": max(abs(v) for v in theta),
                      "balanced": all(abs(v) <= 0.2 for v in theta)}))


def main():
    p = argparse.ArgumentParser()
    sub = p.add_subparsers(dest="cmd", required=True)
    c = sub.add_parser("cosim")
    c.add_argument("plant")
    c.add_argument("controller")
    c.add_argument("--steps", type=int, default=100)
    c.add_argument("--seed", type=int, default=1)
    c.add_argument("--lcm-url", default="", help="mirror the controller on LCM")
    c.set_defaults(fn=cosim)
    v = sub.add_parser("validate")
    v.add_argument("fmus", nargs="+")
    v.set_defaults(fn=validate)
    s = sub.add_parser("simulate")
    s.add_argument("controller")
    s.set_defaults(fn=simulate)
    rp = sub.add_parser("replay")
    rp.add_argument("controller")
    rp.add_argument("--dataset", required=True)
    rp.add_argument("--iteration", type=int, required=True)
    rp.add_argument("--episode", type=int, default=0)
    rp.add_argument("--episode-seed", required=True)
    rp.set_defaults(fn=replay)
    t = sub.add_parser("two-plants")
    t.add_argument("plant")
    t.set_defaults(fn=two_plants)
    sv = sub.add_parser("save")
    sv.add_argument("plant")
    sv.add_argument("--state", required=True)
    sv.set_defaults(fn=save)
    r = sub.add_parser("restore")
    r.add_argument("plant")
    r.add_argument("--state", required=True)
    r.add_argument("--t", type=float, required=True)
    r.set_defaults(fn=restore)
    e = sub.add_parser("errors")
    e.add_argument("fmu")
    e.set_defaults(fn=errors)
    n = sub.add_parser("null-resource")
    n.add_argument("fmu")
    n.set_defaults(fn=null_resource)
    b = sub.add_parser("bench")
    b.add_argument("fmu")
    b.add_argument("--n", type=int, default=2000)
    b.set_defaults(fn=bench)
    q = sub.add_parser("ssp")
    q.add_argument("plant")
    q.add_argument("controller")
    q.add_argument("--steps", type=int, default=100)
    q.set_defaults(fn=ssp)
    a = p.parse_args()
    a.fn(a)


if __name__ == "__main__":
    main()
