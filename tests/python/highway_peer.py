"""highway-env (PyPI) as an outside simulator of planner-svc, over Zenoh, in lockstep at 100 Hz.

Each step publishes the ego's state on lap/<vehicle>/ego and every other car on lap/<vehicle>/obstacles
(our JSON envelope), waits for the lap/<vehicle>/ackermann that answers that state (its stamp), applies it
as the ego's steering angle and acceleration, and advances highway-env by 10 ms. The ego's own controller
is overridden after the road's act(), so the scenario's action space does not matter.

    python highway_peer.py --env highway-v0 --write-track road.txt   # prints {"track": ..., "width_m": ...}
    python highway_peer.py --connect tcp/127.0.0.1:7447 --env highway-v0 --seed 1 --seconds 60

The planner needs the road as a closed track: --write-track writes the scenario's straight road as one side of
an oval (x y yaw rows, the `lap` track format) and prints the width to give planner-svc with it.

Prints one JSON object: collisions (the first ends the run), off-road steps, average speed, overtakes (cars
going our way that were ahead and ended behind), steps without an answer in time.
"""

import argparse
import json
import math
import os
import threading
import time

os.environ.setdefault("SDL_VIDEODRIVER", "dummy")

import gymnasium as gym  # noqa: E402
import highway_env  # noqa: E402,F401  (registers the environments)
import zenoh  # noqa: E402

DT = 0.01
# highway-env's bicycle turns at v sin(atan(tan(delta)/2)) / (L/2); ours at v tan(delta) / wheelbase.
OUR_WHEELBASE = 2.87
# The commanded acceleration is applied within the grip of the car planner-svc plans for (11 m/s^2 each way,
# VehicleParams::metagrandprix): highway-env's kinematic ego has no limit of its own, and a tighter cap would
# have the planner count on braking the car cannot do.
MAX_ACCEL = 11.0


def envelope(kind, msg):
    return json.dumps({"schema": 1, "kind": kind, "msg": msg}).encode()


def write_track(world, path, margin=300.0, radius=400.0, step=5.0):
    """The road's centre line as the first straight of an oval, driven in +x."""
    lanes = [lane for ends in world.road.network.graph.values() for group in ends.values() for lane in group]
    ys = [y for lane in lanes for y in (lane.start[1], lane.end[1])]
    xs = [x for lane in lanes for x in (lane.start[0], lane.end[0])]
    half_lane = lanes[0].width / 2
    centre, width = (min(ys) + max(ys)) / 2, max(ys) - min(ys) + 2 * half_lane
    x0, x1 = min(xs) - margin, max(xs) + margin
    straight = int((x1 - x0) / step)
    turn = int(math.pi * radius / step)
    rows = [(x0 + i * step, centre, 0.0) for i in range(straight)]
    for i in range(turn):
        a = -math.pi / 2 + math.pi * i / turn
        rows.append((x1 + radius * math.cos(a), centre + radius + radius * math.sin(a), a + math.pi / 2))
    rows += [(x1 - i * step, centre + 2 * radius, math.pi) for i in range(straight)]
    for i in range(turn):
        a = math.pi / 2 + math.pi * i / turn
        rows.append((x0 + radius * math.cos(a), centre + radius + radius * math.sin(a), a + math.pi / 2))
    with open(path, "w") as f:
        f.write("".join(f"{x:.3f} {y:.3f} {yaw:.5f}\n" for x, y, yaw in rows))
    print(json.dumps({"track": path, "width_m": width}))


def main():
    p = argparse.ArgumentParser()
    p.add_argument("--connect")
    p.add_argument("--write-track")
    p.add_argument("--env", default="highway-v0")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--seconds", type=float, default=60.0)
    p.add_argument("--vehicles", type=int, default=25)
    p.add_argument("--vehicle", default="ego")
    p.add_argument("--timeout", type=float, default=2.0)
    a = p.parse_args()

    config = {"simulation_frequency": 100, "policy_frequency": 100}
    if a.env == "highway-v0":
        config.update({"vehicles_count": a.vehicles, "lanes_count": 4, "duration": 10 * a.seconds,
                       "other_vehicles_type": "highway_env.vehicle.behavior.IDMVehicle"})
    env = gym.make(a.env, render_mode=None, config=config)
    env.reset(seed=a.seed)
    world = env.unwrapped
    if a.write_track:
        return write_track(world, a.write_track)
    ego = world.vehicle
    wheelbase = ego.LENGTH

    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("connect/endpoints", json.dumps([a.connect]))
    session = zenoh.open(conf)
    answers = {}
    ready = threading.Condition()

    def on_answer(sample):
        m = json.loads(bytes(sample.payload.to_bytes()))["msg"]
        with ready:
            answers[m["stamp_ns"]] = m
            ready.notify_all()

    base = f"lap/{a.vehicle}"
    sub = session.declare_subscriber(f"{base}/ackermann", on_answer)

    others = [v for v in world.road.vehicles if v is not ego]
    ahead = {id(v) for v in others if v.position[0] > ego.position[0] and math.cos(v.heading) > 0}
    passed = set()
    steps, timeouts, off_road, collisions, speed_sum = 0, 0, 0, 0, 0.0
    last_heading, accel, steer, our_steer = ego.heading, 0.0, 0.0, 0.0
    started = time.time()
    connected = False
    while steps * DT < a.seconds:
        # Simulation time from 1 s: a service takes one run (a later run's stamps would be older).
        stamp = 1_000_000_000 + steps * 10_000_000
        yaw_rate = (ego.heading - last_heading) / DT
        state = {"stamp_ns": stamp, "pose": {"x": float(ego.position[0]), "y": float(ego.position[1]),
                 "yaw": float(ego.heading)}, "speed": float(ego.speed), "yaw_rate": float(yaw_rate),
                 "accel": accel, "steer_angle": our_steer}
        obstacles = [{"id": k + 1, "stamp_ns": stamp,
                      "pose": {"x": float(v.position[0]), "y": float(v.position[1]), "yaw": float(v.heading)},
                      "velocity": {"x": float(v.speed * math.cos(v.heading)), "y": float(v.speed * math.sin(v.heading))},
                      "footprint": {"kind": "box", "length": float(v.LENGTH), "width": float(v.WIDTH)}}
                     for k, v in enumerate(others)
                     if math.hypot(*(v.position - ego.position)) < 150.0]
        # Until the first answer the peers may still be finding each other: resend.
        deadline = time.time() + (a.timeout if connected else 15.0)
        answer = None
        while answer is None and time.time() < deadline:
            session.put(f"{base}/obstacles", envelope("obstacles", {"stamp_ns": stamp, "obstacles": obstacles}))
            session.put(f"{base}/ego", envelope("ego_state", state))
            with ready:
                ready.wait_for(lambda: stamp in answers, timeout=a.timeout if connected else 0.2)
                answer = answers.pop(stamp, None)
        if answer is None:
            timeouts += 1
            if not connected:
                break
        else:
            connected = True
            # Ackermann: a target speed reached at `acceleration`, and our steering angle.
            direction = 1.0 if answer["speed"] >= ego.speed else -1.0
            accel = max(-MAX_ACCEL, min(MAX_ACCEL, direction * answer["acceleration"]))
            our_steer = answer["steering_angle"]
            curvature = math.tan(our_steer) / OUR_WHEELBASE
            steer = math.atan(curvature * wheelbase)
        last_heading = ego.heading
        world.road.act()
        ego.action = {"acceleration": accel, "steering": steer}
        world.road.step(DT)
        world.time += DT
        steps += 1
        speed_sum += ego.speed
        off_road += 0 if ego.on_road else 1
        for v in others:
            if id(v) in ahead and v.position[0] < ego.position[0] - v.LENGTH:
                passed.add(id(v))
        if ego.crashed:
            collisions += 1
            break
    print(json.dumps({
        "env": a.env, "seed": a.seed, "steps": steps, "sim_s": round(steps * DT, 2), "collisions": collisions,
        "off_road_steps": off_road, "avg_speed_mps": round(speed_sum / max(steps, 1), 2),
        "overtakes": len(passed), "cars": len(others), "timeouts": timeouts, "connected": connected,
        "wall_s": round(time.time() - started, 1),
    }), flush=True)
    # Zenoh's teardown can wait on a callback that waits for the interpreter: the result is out, so leave.
    os._exit(0)


if __name__ == "__main__":
    main()
