"""Ground truth on Zenoh: the HIL's stand-in for the paper's optical tracker and gyroscopes.

Key: ``<prefix>/<robot>/truth``; payload: JSON ``{cycle, t_s, theta, q, dtheta, dq, ddq, tau_j, tau_m,
acc_true}`` (SI: rad, rad/s, rad/s^2, N m, m/s^2; arrays in joint order; ``acc_true`` the noiseless
specific force in the sensor frame). Published through a non-blocking queue: the cycle never waits.
Faults are injected at run time on ``<prefix>/<robot>/faults`` (see ``virtual_robot.cli.faults_key``).
"""

from __future__ import annotations

from plumbing.jsonenc import dumps
from plumbing.zenoh_session import NonBlockingPublisher
from virtual_robot.sensors import Truth


def truth_key(prefix: str, robot: str) -> str:
    return f"{prefix}/{robot}/truth"


def truth_fields(t: Truth) -> dict[str, object]:
    return {"cycle": t.cycle, "t_s": t.t_s, "theta": t.theta, "q": t.q, "dtheta": t.dtheta, "dq": t.dq,
            "ddq": t.ddq, "tau_j": t.tau_j, "tau_m": t.tau_m, "acc_true": t.acc_true}


def truth_payload(t: Truth) -> bytes:
    return dumps(truth_fields(t))


class TruthPublisher:
    def __init__(self, publisher: NonBlockingPublisher, prefix: str, robot: str) -> None:
        self.publisher = publisher
        self.key = truth_key(prefix, robot)

    def __call__(self, t: Truth) -> None:
        # the dict and its JSON are made in the publisher's thread, off the cycle: the truth's arrays are
        # the cycle's own fresh ones (nobody writes to them later), so the Truth can wait in the queue
        self.publisher.put_expanded(self._records, t)

    def _records(self, t: Truth) -> tuple[tuple[str, dict[str, object]]]:
        return ((self.key, truth_fields(t)),)
