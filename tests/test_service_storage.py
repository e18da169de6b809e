"""Storage checks behind ``start`` refusals: a full disk, an unwritable directory."""

from __future__ import annotations

from pathlib import Path

from capsule_actors.service.service import storage_problem


def test_room_enough_is_no_problem(tmp_path: Path) -> None:
    assert storage_problem(tmp_path, 1) == ""
    assert list(tmp_path.iterdir()) == []  # the probe file is gone


def test_a_full_disk_is_one_line(tmp_path: Path) -> None:
    why = storage_problem(tmp_path, 1 << 62)
    assert why.startswith("disk nearly full: ")
    assert "\n" not in why


def test_a_directory_that_cannot_be_written(tmp_path: Path) -> None:
    missing = tmp_path / "gone"
    why = storage_problem(missing, 1)
    assert why.startswith(f"runs directory {missing} is not writable")


def test_a_running_procedure_is_held_when_the_disk_fills(tmp_path: Path, monkeypatch) -> None:
    import anyio

    import capsule_actors.service.service as svc_mod
    from capsule_actors.service.lifecycle import Lifecycle, State
    from capsule_actors.service.protocol import Request
    from capsule_actors.service.service import ServeConfig, Service

    free = [1 << 40]
    monkeypatch.setattr(svc_mod, "free_bytes", lambda d: free[0])
    svc = Service(None, None, ServeConfig(tmp_path, min_free_bytes=1 << 30))
    svc.lc = Lifecycle(state=State.RUNNING, step="cleaning", procedures=1)

    class _Clock:
        def now_ns(self) -> int:
            return 0

        async def sleep(self, s: float) -> None:
            free[0] = 100 << 20  # 100 MiB left: below a quarter of 1 GiB
            await anyio.sleep(0)

    svc.clock = _Clock()

    async def main() -> None:
        stop = anyio.Event()
        with anyio.move_on_after(5):
            async with anyio.create_task_group() as tg:
                tg.start_soon(svc._watch, tmp_path / "p.mcap", stop, True)
                for _ in range(1000):
                    await anyio.sleep(0)
                    if svc.lc.state is State.HELD:
                        break
                stop.set()
    anyio.run(main)
    assert svc.lc.state is State.HELD
    assert svc._pending_ops == [("hold", "storage: disk nearly full (100 MiB free, hold below "
                                          "256 MiB)")]
    assert any(e.kind == "storage" for e in svc.events.all())
    refused = svc._command(Request(command="resume"))
    assert not refused.ok
    assert refused.error.startswith("resume: disk nearly full")
    free[0] = 1 << 40
    assert svc._command(Request(command="resume")).ok
