"""An episode-style loop with the published openpi-client (PyPI 0.1.2) against `sgwam serve`.

Run by kernels_tests/serve.rs: python openpi_client_episode.py HOST PORT STEPS. The observations
are what openpi's LIBERO example sends: two 224x224 uint8 frames, a float64 state, a prompt.
Exits non-zero (an AssertionError) on any wrong shape, dtype or non-finite action.
"""

import sys
import time

import numpy as np
from openpi_client import websocket_client_policy

host, port, steps = sys.argv[1], int(sys.argv[2]), int(sys.argv[3])
policy = websocket_client_policy.WebsocketClientPolicy(host, port)
meta = policy.get_server_metadata()
assert meta["server"] == "sgwam", meta
H, A, S = meta["action_horizon"], meta["action_dim"], meta["state_dim"]
keys = meta["keys"]
assert keys["images"] == {"image": "observation/image", "wrist_image": "observation/wrist_image"}, keys
assert (keys["state"], keys["prompt"]) == ("observation/state", "prompt"), keys

rng = np.random.default_rng(0)
state = rng.normal(size=S)
latencies = []
for step in range(steps):
    obs = {
        "observation/image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/wrist_image": rng.integers(0, 256, (224, 224, 3), dtype=np.uint8),
        "observation/state": state,
        "prompt": "put the black bowl on the plate",
    }
    t = time.perf_counter()
    out = policy.infer(obs)
    latencies.append((time.perf_counter() - t) * 1e3)
    actions = out["actions"]
    assert isinstance(actions, np.ndarray), type(actions)
    assert actions.shape == (H, A) and actions.dtype == np.float32, (actions.shape, actions.dtype)
    assert np.isfinite(actions).all(), actions
    assert out["server_timing"]["infer_ms"] > 0, out["server_timing"]
    # The robot moves: the next state follows the first action, as in a control loop.
    state = state + 0.01 * np.resize(actions[0].astype(np.float64), S)

# A bad request is a RuntimeError (a text frame), and the same connection serves the next one.
try:
    policy.infer({"prompt": "no images"})
    raise AssertionError("a request without images was answered")
except RuntimeError as e:
    assert "missing key" in str(e), e
assert policy.infer(obs)["actions"].shape == (H, A)

print(f"openpi-client episode: {steps} steps, actions {H}x{A} float32 finite, "
      f"median round trip {np.median(latencies):.1f} ms")
