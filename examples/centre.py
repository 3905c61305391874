"""Learn a task sonqld was not written for, through a running sonqld daemon and learner.

A point on a line drifts; the actions push it; the reward is +1 near the centre, -1 far off.
This script is the plant: it publishes observations, executes the daemon's actions, and at
the end scores the learnt (greedy) policy against random actions. Needs zenoh, msgpack, numpy.
    sonqld learn --config examples/centre.toml &  sonqld run --config examples/centre.toml &
    python examples/centre.py --seed 0
"""

import argparse
import json
import queue

import msgpack
import numpy as np
import zenoh

ap = argparse.ArgumentParser()
ap.add_argument("--listen", default="tcp/127.0.0.1:7447")
ap.add_argument("--steps", type=int, default=1500, help="learning steps")
ap.add_argument("--seed", type=int, default=0)
args = ap.parse_args()
KEY, ACTIONS = "sonql/pointer1/centre", np.linspace(-0.2, 0.2, 5)
rng = np.random.default_rng(args.seed)


def pack(schema: str, **fields: object) -> bytes:
    return msgpack.packb({"schema": schema, "schema_version": "1.0", **fields})


def reward(x: float) -> float:
    return 1.0 if abs(x) < 0.15 else -1.0 if abs(x) > 0.5 else 0.0


conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("scouting/multicast/enabled", "false")
conf.insert_json5("listen/endpoints", json.dumps([args.listen]))
session = zenoh.open(conf)
actions: queue.Queue[float] = queue.Queue()
session.declare_subscriber(
    f"{KEY}/action", lambda s: actions.put(msgpack.unpackb(s.payload.to_bytes())["actions"]["push"])
)
seq, x, r, end = 0, rng.uniform(-1, 1), 0.0, None


def step(policy: object) -> float:
    """Publish what the point senses, execute one action, move: the reward of that step."""
    global seq, x, r, end
    obs = {"seq": seq, "stamp": seq * 0.1, "states": {"push": [x]}, "rewards": {"push": r}}
    if end is not None:
        obs["end_states"] = {"push": [end]}
    payload, seq, end = pack("sonql.observation", **obs), seq + 1, None
    session.put(f"{KEY}/observation", payload)
    while policy is None:  # the daemon's action; say it again if it was missed
        try:
            a = actions.get(timeout=1.0)
            break
        except queue.Empty:
            session.put(f"{KEY}/observation", payload)
    else:
        a = rng.choice(ACTIONS)
    x = float(np.clip(x + a + rng.normal(0.0, 0.02), -1.0, 1.0))
    r = reward(x)
    if seq % 40 == 0:  # a new episode at a random start
        end, x = x, rng.uniform(-1, 1)
    return r


for _ in range(args.steps):
    step(None)
request = pack("sonql.admin_request", command="epsilon", value=0.0)  # greedy from now on
assert any(r.ok for r in session.get(f"{KEY}/push/admin/epsilon", payload=request)), "no daemon"
greedy = np.mean([step(None) for _ in range(400)])
random = np.mean([step("random") for _ in range(400)])
print(json.dumps({"seed": args.seed, "greedy": greedy, "random": random}))
session.close()
