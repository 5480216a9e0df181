#!/usr/bin/env python3
"""A plant for `mbmpc run` with `plant.external = true`, in Python: the robot-bridge
contract of docs/robot.md in one file, around a stand-in robot (a cart-pole integrated
here in plain Python). Replace `CartPole` with your robot's driver; the rest is
the protocol and stays as it is.

    lcm-gen --python --ppath /tmp/mbmpc-py lcmtypes/*.lcm
    PYTHONPATH=.deps/python:/tmp/mbmpc-py python3 examples/robot_bridge.py \\
        --config configs/cartpole-smoke.toml --url "udpm://239.255.76.67:7667?ttl=0"
    target/release/mbmpc run configs/cartpole-smoke.toml --set plant.external=true \\
        --set 'lcm.url="udpm://239.255.76.67:7667?ttl=0"'

It reads from the config what the run's processes read: `lcm.prefix`, `lcm.mode`
(lockstep or realtime), `lcm.resend_ms`, `lcm.command_timeout_ms`,
`plant.control_period`, `task.action_low` / `action_high` (torques are clamped to them
here too: the bridge does not trust the network) and `task.terminate`.
"""

import argparse
import math
import os
import random
import signal
import sys
import time
import tomllib

import lcm
import mbmpc  # lcm-gen --python output of lcmtypes/

ROLE = "sim"  # the plant's role name in process_status_t, whoever drives the plant


class CartPole:
    """The stand-in robot: a cart on a rail with a pole, driven by a force on the cart.
    The interface a real driver provides: `reset(rng)` brings the robot to its start
    state, `apply(u, dt)` drives it with the torques `u` for `dt` seconds and returns
    when they are done, `observe()` returns joint positions, velocities, the torques
    applied, and the tracked points' positions and velocities (none here)."""

    CART, POLE, HALF_LENGTH, GRAVITY, DAMPING = 10.5, 5.0, 0.3, 9.81, 1.0

    def __init__(self):
        self.x = [0.0, 0.0, 0.0, 0.0]  # slider (m), hinge (rad), their velocities
        self.tau = [0.0, 0.0]  # per joint: the force on the slider, none on the hinge

    def reset(self, rng, noise=0.01):
        self.x = [rng.uniform(-noise, noise) for _ in range(4)]
        self.tau = [0.0, 0.0]

    def apply(self, u, dt, substeps=20):
        force = u[0]
        h = dt / substeps
        m, M, l, g = self.POLE, self.CART, self.HALF_LENGTH, self.GRAVITY
        for _ in range(substeps):
            x, th, xd, thd = self.x
            s, c = math.sin(th), math.cos(th)
            f = force - self.DAMPING * xd
            tmp = (f + m * l * thd * thd * s) / (M + m)
            thdd = (g * s - c * tmp - self.DAMPING * thd / (m * l)) / (
                l * (4.0 / 3.0 - m * c * c / (M + m))
            )
            xdd = tmp - m * l * thdd * c / (M + m)
            xd += h * xdd
            thd += h * thdd
            self.x = [x + h * xd, th + h * thd, xd, thd]
        self.tau = [force, 0.0]

    def observe(self):
        return self.x[:2], self.x[2:], list(self.tau), [], []


class Bridge:
    def __init__(self, cfg, url, robot):
        lc = cfg.get("lcm", {})
        self.prefix = lc.get("prefix", "MBMPC_")
        self.realtime = lc.get("mode", "lockstep") == "realtime"
        self.resend = lc.get("resend_ms", 200) / 1000.0
        self.timeout = lc.get("command_timeout_ms", 5000) / 1000.0
        self.period = cfg["plant"]["control_period"]
        task = cfg["task"]
        self.low, self.high = task["action_low"], task["action_high"]
        self.terminate = task.get("terminate", [])
        self.robot = robot
        self.lcm = lcm.LCM(url)
        self.lcm.subscribe(self.prefix + "EPISODE", self.on_episode)
        self.lcm.subscribe(self.prefix + "COMMAND", self.on_command)
        self.episode = None  # the episode being stepped: a dict
        self.controls = []  # episode_control_t received, in order
        self.latest = None  # (command, arrival time) answering the current state
        self.dropped = 0  # malformed messages
        self.last_beat = 0.0
        self.shutdown = False

    # -- the protocol --------------------------------------------------------------

    def status(self, state, message=""):
        msg = mbmpc.process_status_t()
        msg.utime = int(time.time() * 1e6)
        msg.process = ROLE
        msg.pid = os.getpid()
        msg.state = state
        msg.message = message
        self.lcm.publish(self.prefix + "PROCESS_STATUS", msg.encode())
        self.last_beat = time.monotonic()

    def on_episode(self, _channel, data):
        try:
            self.controls.append(mbmpc.episode_control_t.decode(data))
        except Exception:  # wrong fingerprint, truncated: dropped and counted
            self.dropped += 1

    def on_command(self, _channel, data):
        try:
            cmd = mbmpc.robot_command_t.decode(data)
        except Exception:  # wrong fingerprint, truncated: dropped and counted
            self.dropped += 1
            return
        ep = self.episode
        if ep is None or (cmd.iteration, cmd.episode) != (ep["iteration"], ep["episode"]):
            return  # a late answer to an episode that is over
        if cmd.seq > ep["seq"] or (self.latest and cmd.seq <= self.latest[0].seq):
            return  # not for a state we sent, or older than the one we hold
        self.latest = (cmd, time.monotonic())

    def torques(self, cmd):
        """The command's torques clamped to the task's bounds, or None when malformed."""
        u = list(cmd.joint_torque)
        if len(u) != len(self.low) or not all(math.isfinite(v) for v in u):
            return None
        return [min(max(v, lo), hi) for v, lo, hi in zip(u, self.low, self.high)]

    def publish_state(self, status):
        ep = self.episode
        q, qd, tau, points, point_vel = self.robot.observe()
        msg = mbmpc.robot_state_t()
        msg.utime = int(round(ep["seq"] * self.period * 1e6))
        msg.seq = ep["seq"]
        msg.iteration, msg.episode = ep["iteration"], ep["episode"]
        msg.num_joints = len(q)
        msg.joint_position, msg.joint_velocity, msg.joint_torque_measured = q, qd, tau
        msg.num_points = len(points)
        msg.point_position, msg.point_velocity = points, point_vel
        msg.status = status
        msg.faults, msg.deadline_misses = ep["faults"], ep["misses"]
        msg.command_seq = ep["applied"]
        self.lcm.publish(self.prefix + "STATE", msg.encode())
        ep["sent"] = time.monotonic()
        if status != mbmpc.robot_state_t.STATUS_RUNNING:
            self.episode = None

    def terminated(self):
        q, qd, _, points, point_vel = self.robot.observe()
        flat = lambda rows: [v for r in rows for v in r]
        x = list(q) + list(qd) + flat(points) + flat(point_vel)
        def out(t):
            i = t["index"]
            return i >= len(x) or not math.isfinite(x[i]) or abs(x[i]) > t["max_abs"]

        return any(out(t) for t in self.terminate)

    def step(self, u, applied):
        """Drives the robot for one control period and publishes the state after it."""
        ep = self.episode
        self.robot.apply(u, self.period)
        ep["seq"] += 1
        ep["applied"] = applied
        ep["first_sent"] = time.monotonic()
        done = ep["seq"] >= ep["steps"] or self.terminated()
        if not self.realtime:
            self.latest = None  # lock-step: the next state needs its own answer
        self.publish_state(
            mbmpc.robot_state_t.STATUS_DONE if done else mbmpc.robot_state_t.STATUS_RUNNING
        )

    def handle_controls(self):
        while self.controls:
            ctl = self.controls.pop(0)
            if ctl.action == mbmpc.episode_control_t.ACTION_RESET:
                self.robot.reset(random.Random(ctl.seed))
                now = time.monotonic()
                self.episode = dict(
                    iteration=ctl.iteration, episode=ctl.episode, steps=max(ctl.steps, 1),
                    seq=0, faults=0, misses=0, applied=-1, sent=now, first_sent=now,
                    next_tick=now + self.period,
                )
                self.latest = None
                self.publish_state(mbmpc.robot_state_t.STATUS_RUNNING)
            elif ctl.action == mbmpc.episode_control_t.ACTION_STOP and self.episode:
                self.publish_state(mbmpc.robot_state_t.STATUS_DONE)
            elif ctl.action == mbmpc.episode_control_t.ACTION_SHUTDOWN:
                # The experiment is over: a real robot holds or parks the arm here.
                self.shutdown = True

    def lockstep(self):
        ep = self.episode
        if self.latest and self.latest[0].seq == ep["seq"]:
            u = self.torques(self.latest[0])
            if u is None:
                ep["faults"] += 1
                self.step([0.0] * len(self.low), -1)
            else:
                self.step(u, self.latest[0].seq)
        elif time.monotonic() - ep["first_sent"] > self.timeout:
            ep["faults"] += 1
            self.publish_state(mbmpc.robot_state_t.STATUS_FAULT)
        elif time.monotonic() - ep["sent"] > self.resend:
            self.publish_state(mbmpc.robot_state_t.STATUS_RUNNING)

    def realtime_tick(self):
        ep = self.episode
        now = time.monotonic()
        if now < ep["next_tick"]:
            return
        if now > ep["next_tick"] + self.period:
            ep["misses"] += 1
        u, applied = None, -1
        if self.latest and now - self.latest[1] <= self.timeout:
            cmd = self.latest[0]
            if cmd.seq != ep["seq"]:
                ep["misses"] += 1  # the controller missed this period: hold its last
            u, applied = self.torques(cmd), cmd.seq
        if u is None:  # none fresh, or malformed: zero torque, a fault
            ep["faults"] += 1
            u, applied = [0.0] * len(self.low), -1
        ep["next_tick"] = max(ep["next_tick"] + self.period, now)
        self.step(u, applied)

    def run(self):
        self.status(mbmpc.process_status_t.STATE_READY)
        while not self.shutdown and not STOP:
            wait = 0.02
            if self.realtime and self.episode:
                wait = min(wait, max(0.0, self.episode["next_tick"] - time.monotonic()))
            self.lcm.handle_timeout(max(1, int(wait * 1000)))
            if time.monotonic() - self.last_beat >= 1.0:
                self.status(mbmpc.process_status_t.STATE_READY)  # heartbeat
            self.handle_controls()
            if self.episode:
                (self.realtime_tick if self.realtime else self.lockstep)()
        self.status(mbmpc.process_status_t.STATE_EXITING)
        if self.dropped:
            print("bridge: %d malformed messages dropped" % self.dropped, file=sys.stderr)


STOP = False


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--config", required=True, help="the experiment's mbmpc config (TOML)")
    ap.add_argument(
        "--url", help="LCM URL (default: the config's lcm.url, else LCM_DEFAULT_URL, else mbmpc's)"
    )
    ap.add_argument("--prefix", help="channel prefix (default: the config's lcm.prefix)")
    args = ap.parse_args()
    with open(args.config, "rb") as f:
        cfg = tomllib.load(f)
    if args.prefix:
        cfg.setdefault("lcm", {})["prefix"] = args.prefix
    url = (
        args.url
        or cfg.get("lcm", {}).get("url")
        or os.environ.get("LCM_DEFAULT_URL")
        or "udpm://239.255.76.67:7667?ttl=0"  # mbmpc's default: ttl=0, this machine only
    )

    def stop(*_):
        global STOP
        STOP = True

    signal.signal(signal.SIGTERM, stop)
    signal.signal(signal.SIGINT, stop)
    bridge = Bridge(cfg, url, CartPole())
    try:
        bridge.run()
    except Exception as e:  # say why on the bus, so that the run stops with it
        bridge.status(mbmpc.process_status_t.STATE_ERROR, "%s: %s" % (type(e).__name__, e))
        raise


if __name__ == "__main__":
    main()
