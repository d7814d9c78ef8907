#!/usr/bin/env python3
"""Reference robot client of the tasklevel hardware bridge (standard library only).

The bridge (``bridge`` process) takes the simulator's place on the tasklevel bus and
serves one robot over TCP, newline-delimited JSON. This file shows the robot side:

* ``PouringRobot`` -- subclass it and implement one method per stage boundary, each
  doing the robot's work for that stage and returning what it measured (the raw fields
  of README.md, "Running on a robot"). Nothing in it knows about sockets, so it can sit
  inside a ROS node or any robot's control loop.
* ``BridgeClient`` -- speaks the protocol: hello/welcome, one ``observe`` per boundary
  (x0..x4), ``act`` replies at the grasp and the move (and after the move, naming the
  flow-control strategy, when the robot and the run both have more than tipping),
  ``episode_end``; an ``error`` reply raises ``BridgeError`` naming the field.

Run ``python3 launch/robot_client.py --demo --port PORT`` to drive the bridge with a toy
robot (a few lines of made-up physics) for as many episodes as the bridge's run has
(``--strategies tip,shake`` for a toy robot that can shake too).
"""

import argparse
import json
import math
import random
import socket
import sys

PROTOCOL_VERSION = 3


class BridgeError(RuntimeError):
    """The bridge refused a line (its ``error`` reply)."""

    def __init__(self, reply):
        self.code = reply.get("code")
        self.field = reply.get("field")
        super().__init__("%s%s: %s" % (self.code, " (%s)" % self.field if self.field else "",
                                       reply.get("message")))


class PouringRobot:
    """One method per stage of the pouring task; each returns the raw fields measured at
    the boundary it ends at (a dict; fields measured at an earlier boundary of the same
    episode need not be repeated). ``strategies`` lists the flow-control strategies it
    implements: ``"tip"`` (``flow_control``) and/or ``"shake"`` (``shake``)."""

    strategies = ("tip",)

    def start(self, episode):
        """Ready for episode ``episode``; return the raw fields of x0: receiver_center
        (and receiver_corners for the redundant features) and ``context``, what the robot
        knows of this episode's cups and material (receiver_mouth, receiver_height,
        source_size, grain_radius, grain_friction, grain_restitution, fill)."""
        raise NotImplementedError

    def grasp(self, episode, grasp_ratio):
        """Grasp the source cup at ``grasp_ratio`` of its height and lift it. Return
        ``(executed_action, raw)``: the action run (e.g. ``[grasp_ratio]``) and the raw
        fields of x1 (grasp_height)."""
        raise NotImplementedError

    def move_to_pour(self, episode, pour_x, pour_z):
        """Bring the cup's lip to (pour_x, pour_z) relative to the receiver's rim centre.
        Return ``(executed_action, raw)`` with the raw fields of x2
        (receiver_displacement, collision, lip)."""
        raise NotImplementedError

    def flow_control(self, episode, target):
        """Tip and pour until ``target`` (the fraction of the material to pour, which the
        bridge sends with every ``act`` and ``ack``) is reached; return the raw fields of
        x3 (flow: left_source, center, spread)."""
        raise NotImplementedError

    def shake(self, episode, amplitude, frequency, target):
        """Tilt the cup to the fixed shaking angle and shake it along its axis, ``amplitude``
        m about the pouring point at ``frequency`` Hz, until ``target`` is reached. Return
        ``(executed_action, raw)``: the shake run (``[amplitude, frequency]``) and the raw
        fields of x3. Only for robots whose ``strategies`` has ``"shake"``."""
        raise NotImplementedError

    def settle(self, episode):
        """Let the material settle; return the raw fields of x4 (poured, spilled)."""
        raise NotImplementedError


class BridgeClient:
    """Drives a ``PouringRobot`` through the bridge's protocol."""

    def __init__(self, host, port, robot, name="python reference client", timeout=600.0):
        self.robot = robot
        self.sock = socket.create_connection((host, port), timeout=timeout)
        self.reader = self.sock.makefile("r", encoding="utf-8", newline="\n")
        self.welcome = self.send({"type": "hello", "protocol": PROTOCOL_VERSION,
                                  "robot": name, "observations": "raw",
                                  "strategies": list(robot.strategies)})
        if self.welcome.get("type") != "welcome":
            raise RuntimeError("unexpected answer to hello: %r" % self.welcome)

    def send(self, message):
        """Sends one message and returns the bridge's reply (raises on an error reply)."""
        self.sock.sendall((json.dumps(message) + "\n").encode("utf-8"))
        line = self.reader.readline()
        if not line:
            raise ConnectionError("the bridge closed the connection")
        reply = json.loads(line)
        if reply.get("type") == "error":
            raise BridgeError(reply)
        return reply

    def observe(self, episode, stage, raw, executed=None):
        message = {"type": "observe", "episode": episode, "stage": stage, "raw": raw}
        if executed is not None:
            message["executed"] = list(executed)
        return self.send(message)

    def run_episode(self, episode, stop_after_stage=None):
        """One episode; returns the bridge's ``episode_done`` reply (or None when
        ``stop_after_stage`` breaks it off after that boundary, as a crash would)."""
        robot = self.robot
        act = self.observe(episode, 0, robot.start(episode))
        if stop_after_stage == 0:
            return None
        executed, raw = robot.grasp(episode, act["action"][0])
        act = self.observe(episode, 1, raw, executed)
        if stop_after_stage == 1:
            return None
        executed, raw = robot.move_to_pour(episode, *act["action"])
        reply = self.observe(episode, 2, raw, executed)
        if reply["type"] == "act" and reply.get("strategy") == "shake":
            executed, raw = robot.shake(episode, *reply["action"], reply["target"])
            self.observe(episode, 3, raw, executed)
        else:
            self.observe(episode, 3, robot.flow_control(episode, reply["target"]))
        x4 = robot.settle(episode)
        self.observe(episode, 4, x4)
        return self.send({"type": "episode_end", "episode": episode,
                          "poured": x4["poured"], "spilled": x4["spilled"]})

    def close(self):
        self.reader.close()
        self.sock.close()


class ToyRobot(PouringRobot):
    """A made-up robot for demos and tests: the receiver stands at a random place, the
    lip ends where it was sent, and the amount poured falls off away from a sweet spot."""

    def __init__(self, seed, strategies=("tip",)):
        self.rng = random.Random(seed)
        self.lip = [0.0, 0.0, 0.0]
        self.strategies = tuple(strategies)

    CONTEXT = {"receiver_mouth": 0.045, "receiver_height": 0.07, "source_size": 0.03,
               "grain_radius": 0.004, "grain_friction": 0.4, "grain_restitution": 0.1,
               "fill": 0.45}

    def start(self, episode):
        self.center = [0.2 + self.rng.uniform(-0.02, 0.02), self.rng.uniform(-0.02, 0.02), 0.07]
        return {"receiver_center": self.center, "context": dict(self.CONTEXT)}

    def grasp(self, episode, grasp_ratio):
        self.grasp_ratio = grasp_ratio
        return [grasp_ratio], {"grasp_height": min(1.0, max(0.0, grasp_ratio + self.rng.gauss(0, 0.01)))}

    def move_to_pour(self, episode, pour_x, pour_z):
        self.lip = [pour_x + self.rng.gauss(0, 0.002), 0.0, pour_z]
        return [pour_x, pour_z], {"receiver_displacement": [0.0, 0.0], "collision": 0.0,
                                  "lip": self.lip}

    def flow_control(self, episode, target):
        self.target = target
        return {"flow": {"left_source": target, "center": [self.lip[0] + 0.01, 0.0],
                         "spread": 0.004 + 0.02 * self.lip[2]}}

    def shake(self, episode, amplitude, frequency, target):
        # The grains fall close under the lip; a weak shake leaves some in the cup.
        self.target = target * min(1.0, amplitude * frequency / 0.03)
        return [amplitude, frequency], {
            "flow": {"left_source": self.target, "center": [self.lip[0] + 0.003, 0.0],
                     "spread": 0.002 + 0.3 * amplitude}}

    def settle(self, episode):
        miss = abs(self.lip[0] + 0.02) + 0.1 * self.lip[2]
        poured = self.target * math.exp(-(miss / 0.04) ** 2)
        return {"poured": poured, "spilled": self.target - poured}


def main():
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, required=True, help="the bridge's port")
    parser.add_argument("--demo", action="store_true", help="drive the toy robot")
    parser.add_argument("--seed", type=int, default=1, help="toy robot seed")
    parser.add_argument("--strategies", default="tip",
                        help="flow-control strategies of the toy robot: tip, shake or tip,shake")
    parser.add_argument("--break-episode", type=int, default=None,
                        help="drop the connection after x1 of this episode and reconnect "
                             "(shows how the bridge records an aborted episode)")
    args = parser.parse_args()
    if not args.demo:
        parser.error("only --demo is built in; subclass PouringRobot for a real robot")
    strategies = [s for s in args.strategies.split(",") if s]
    if not strategies or any(s not in ("tip", "shake") for s in strategies):
        parser.error("--strategies: a comma-separated list of tip and shake, got %r"
                     % args.strategies)
    robot = ToyRobot(args.seed, strategies)
    client = BridgeClient(args.host, args.port, robot)
    episode, total = client.welcome["episode"], client.welcome["episodes"]
    while total == 0 or episode < total:
        if episode == args.break_episode:
            client.run_episode(episode, stop_after_stage=1)
            client.close()
            args.break_episode = None
            client = BridgeClient(args.host, args.port, robot)
            episode = client.welcome["episode"]
            continue
        done = client.run_episode(episode)
        print("episode %d: return %.4f" % (episode, done["return"]), flush=True)
        episode += 1
    client.close()


if __name__ == "__main__":
    try:
        main()
    except (BridgeError, ConnectionError, OSError) as e:
        print("robot_client: %s" % e, file=sys.stderr)
        sys.exit(1)
