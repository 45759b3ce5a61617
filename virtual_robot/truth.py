"""Ground truth on Zenoh: the HIL's stand-in for the paper's optical tracker and gyroscopes.

Key: ``<prefix>/<robot>/truth``; payload: JSON ``{cycle, t_s, theta, q, dtheta, dq, ddq, tau_j, tau_m,
acc_true}`` (SI: rad, rad/s, rad/s^2, N m, m/s^2; arrays in joint order; ``acc_true`` the noiseless
specific force in the sensor frame). Published through a non-blocking queue: the cycle never waits.
Faults are injected at run time on ``<prefix>/<robot>/faults`` (see ``virtual_robot.cli.faults_key``).
"""

from __future__ import annotations

import json

from drivers.zenoh_session import NonBlockingPublisher
from virtual_robot.sensors import Truth


def truth_key(prefix: str, robot: str) -> str:
    return f"{prefix}/{robot}/truth"


def truth_payload(t: Truth) -> bytes:
    return json.dumps({
        "cycle": t.cycle, "t_s": t.t_s, "theta": t.theta.tolist(), "q": t.q.tolist(), "dtheta": t.dtheta.tolist(),
        "dq": t.dq.tolist(), "ddq": t.ddq.tolist(), "tau_j": t.tau_j.tolist(), "tau_m": t.tau_m.tolist(),
        "acc_true": t.acc_true.tolist(),
    }).encode()


class TruthPublisher:
    def __init__(self, publisher: NonBlockingPublisher, prefix: str, robot: str) -> None:
        self.publisher = publisher
        self.key = truth_key(prefix, robot)

    def __call__(self, t: Truth) -> None:
        self.publisher.put(self.key, truth_payload(t))
