"""1e5 fuzzed frames and fuzzed requests on every Zenoh key through the real cycle
(tests/fuzz_gateway.py): no exception escapes, every bad input is counted or refused, no command
exceeds a limit or the rate limit, none is enabled unless ACTIVE."""

from __future__ import annotations

from tests.fuzz_gateway import fuzz


def test_fuzzed_frames_and_requests_never_get_past_the_safety_layer() -> None:
    res, gw = fuzz(100_000, 5_000, seed=14, channel="fuzz-ci")
    assert res.exceptions == []
    assert res.bad_frames > 5_000 and res.bad_uncounted == 0
    assert res.requests == 5_000 and res.requests_refused > 1_000
    assert res.commands > 10_000
    assert (res.limit_violations, res.rate_violations, res.enabled_not_active) == (0, 0, 0)
    assert gw.assembler.errors.foreign > 0 and gw.assembler.errors.sync_rejected > 0
