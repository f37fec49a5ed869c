"""Overload and a CI-sized soak against the live service (`clients.bench_load`).

The full runs are scripts (`hrm bench overload`: 10 kHz for 30 s; `hrm bench soak`:
1 kHz for 10 min); these are 3 s versions that check the same properties.
"""

from __future__ import annotations

from clients.bench_load import run_load
from tests.conftest import Client

#: RSS may move by allocator noise; a leak of one estimate's worth per command would be > 10 MiB
RSS_TOLERANCE_MIB = 3.0


def test_overload_10khz_latest_wins_flat_memory(service_factory, client_factory) -> None:
    svc = service_factory()
    c: Client = client_factory()
    c.wait_ready()
    r = run_load(c.session, svc.proc.pid, "test", rate=10_000.0, duration=3.0, window=0.5)
    print(f"\noverload 3 s: sent {r.sent}, reached {r.arrived}, estimated {r.received}, "
          f"conflated {r.dropped}, RSS growth {r.rss_growth():+.2f} MiB")
    assert r.sent >= 0.9 * 30_000  # the publisher really ran at ~10 kHz
    assert not r.bad, r.bad[:5]  # every estimate names a command that was sent, in order, once
    assert r.dropped > 0.5 * r.sent  # latest wins: most commands are conflated away ...
    assert r.received >= 100  # ... while the service keeps estimating at its own pace
    assert r.received + r.dropped <= r.arrived <= r.sent
    assert abs(r.rss_growth()) < RSS_TOLERANCE_MIB
    assert c.status() is not None  # still answering


def test_soak_ci_sized_1khz(service_factory, client_factory) -> None:
    svc = service_factory()
    c: Client = client_factory()
    c.wait_ready()
    r = run_load(c.session, svc.proc.pid, "test", rate=1000.0, duration=3.0, window=1.0)
    assert not r.bad, r.bad[:5]
    print(f"\nsoak 3 s: sent {r.sent}, reached {r.arrived}, estimated {r.received}, "
          f"conflated {r.dropped}, RSS growth {r.rss_growth():+.2f} MiB")
    assert r.received >= 0.5 * r.sent  # at 1 kHz the service mostly keeps up
    assert r.received + r.dropped <= r.arrived <= r.sent
    assert abs(r.rss_growth()) < RSS_TOLERANCE_MIB
    p99 = [w["p99_us"] for w in r.windows if "p99_us" in w]
    assert max(p99) < 50_000  # no window where latency ran away (50 ms)
