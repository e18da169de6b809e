"""Virtual clock: jumps to the next timer, exact nanoseconds, fixed ordering."""

from __future__ import annotations

import anyio

from capsule_actors.runtime.clock import VirtualClock, run_virtual


def test_virtual_time_jumps_to_each_deadline_exactly_in_order() -> None:
    async def main() -> list[tuple[str, int]]:
        clock = VirtualClock()
        seen: list[tuple[str, int]] = []

        async def sleeper(name: str, t_ns: int) -> None:
            await clock.sleep_until(t_ns)
            seen.append((name, clock.now_ns()))

        async with anyio.create_task_group() as tg:
            tg.start_soon(sleeper, "late", 3_600_000_000_007)  # one virtual hour
            tg.start_soon(sleeper, "early", 1_000_000_001)
            tg.start_soon(sleeper, "same-a", 2_000_000_000)
            tg.start_soon(sleeper, "same-b", 2_000_000_000)
        return seen

    assert run_virtual(main) == [("early", 1_000_000_001), ("same-a", 2_000_000_000),
                                 ("same-b", 2_000_000_000), ("late", 3_600_000_000_007)]


def test_anyio_sleep_and_fail_after_use_virtual_time() -> None:
    async def main() -> tuple[int, bool]:
        clock = VirtualClock()
        await anyio.sleep(0.25)
        timed_out = False
        with anyio.move_on_after(10.0) as scope:
            await anyio.sleep(1e6)
        timed_out = scope.cancelled_caught
        return clock.now_ns(), timed_out

    now_ns, timed_out = run_virtual(main, start_ns=5)
    assert timed_out
    assert abs(now_ns - (5 + 10_250_000_000)) <= 2  # float deadlines of anyio: within 2 ns


def test_sleep_until_past_returns_without_moving_time() -> None:
    async def main() -> int:
        clock = VirtualClock()
        await clock.sleep_until(1_000)
        await clock.sleep_until(10)
        await clock.sleep(0.0)
        return clock.now_ns()

    assert run_virtual(main) == 1_000


def test_a_virtual_deadlock_fails_loudly_instead_of_hanging() -> None:
    from functools import partial

    import pytest

    from capsule_actors.runtime.clock import VirtualDeadlock, VirtualEventLoop

    async def main() -> None:
        await anyio.Event().wait()  # nobody will ever set it, and no timer exists

    with pytest.raises(VirtualDeadlock, match="every task waits"):
        anyio.run(main, backend="asyncio",
                  backend_options={"loop_factory": partial(VirtualEventLoop, 0, 0.05)})


def test_scaled_wall_clock_runs_at_its_rate(monkeypatch) -> None:
    import time as _time

    import pytest

    from capsule_actors.runtime.clock import ScaledWallClock

    real = [1_000_000_000]
    monkeypatch.setattr(_time, "monotonic_ns", lambda: real[0])
    clock = ScaledWallClock(0.25)
    t0 = clock.now_ns()
    real[0] += 400_000_000  # 0.4 real seconds
    assert clock.now_ns() - t0 == 100_000_000  # 0.1 clock seconds
    for bad in (0.0, 1.5, float("nan")):
        with pytest.raises(ValueError, match="rate"):
            ScaledWallClock(bad)
