"""The flow a MAVSDK-Python (native binding, ``mavsdk`` >= 4) user writes for an offboard
multirotor, run against one vehicle: connect, ask for the telemetry rates, wait for local
position and home, arm, take off, fly offboard north, land, disarm.

    python tests/clients/mavsdk_flow.py udpout://127.0.0.1:15760

Prints one JSON object a line per step (``{"step", "ok", "detail", "t_s"}``) and exits 0 when
every step passed. Nothing here knows which autopilot answers: the same script flies the
simulator's two flavours and the real ArduCopter and PX4 builds.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import sys
import time

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.offboard import OffboardAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.action import ActionError, ActionResult
from mavsdk.plugins.offboard import VelocityNedYaw

STEPS = ("connect", "telemetry rates", "local position", "home", "arm", "take off", "offboard north", "land",
         "disarm")


class Flow:
    def __init__(self) -> None:
        self.t0 = time.monotonic()
        self.passed: list[str] = []

    def report(self, step: str, ok: bool, detail: str = "") -> bool:
        print(json.dumps({"step": step, "ok": ok, "detail": detail, "t_s": round(time.monotonic() - self.t0, 2)}),
              flush=True)
        if ok:
            self.passed.append(step)
        return ok


async def first(gen, pred, timeout_s: float):
    """The first item of an async telemetry stream that satisfies ``pred``, or None."""
    async def scan():
        async for item in gen:
            if pred(item):
                return item
    try:
        return await asyncio.wait_for(scan(), timeout_s)
    except asyncio.TimeoutError:
        return None


async def fly(url: str, ready_timeout_s: float, flow: Flow) -> None:
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as mavsdk:
        await mavsdk.add_any_connection(url)
        drone = await mavsdk.first_autopilot(timeout_s=30.0)
        if not flow.report("connect", drone is not None, url):
            return
        telemetry, action, offboard = TelemetryAsync(drone), ActionAsync(drone), OffboardAsync(drone)

        try:  # ArduCopter streams nothing until asked (its stock stream rates are 0)
            for set_rate, hz in ((telemetry.set_rate_position_velocity_ned, 10.0), (telemetry.set_rate_position, 5.0),
                                 (telemetry.set_rate_home, 1.0), (telemetry.set_rate_in_air, 5.0),
                                 (telemetry.set_rate_landed_state, 5.0)):
                await set_rate(hz)
            flow.report("telemetry rates", True)
        except Exception as e:  # noqa: BLE001 - a client error is a failed step, reported
            flow.report("telemetry rates", False, repr(e))
            return

        health = await first(telemetry.subscribe_health(), lambda h: h.is_local_position_ok, ready_timeout_s)
        pv = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True, 10.0) if health else None
        if not flow.report("local position", pv is not None,
                           "" if pv is None else f"down {pv.position.down_m:.2f} m"):
            return
        health = await first(telemetry.subscribe_health(), lambda h: h.is_home_position_ok, ready_timeout_s)
        home = await first(telemetry.subscribe_home(), lambda _: True, 10.0) if health else None
        if not flow.report("home", home is not None,
                           "" if home is None else f"{home.latitude_deg:.6f}, {home.longitude_deg:.6f}"):
            return

        # is_armable needs SYS_STATUS, which ArduCopter streams only when asked (MAVSDK's rate
        # setters do not): so, as users do, arm and try again while the vehicle says not yet
        refusals: list[str] = []
        armed = None
        for _ in range(20):
            try:
                await action.arm()
                armed = await first(telemetry.subscribe_armed(), bool, 10.0)
                break
            except ActionError as e:
                if e.result not in (ActionResult.COMMAND_DENIED, ActionResult.FAILED, ActionResult.BUSY,
                                    ActionResult.TIMEOUT):
                    flow.report("arm", False, repr(e))
                    return
                refusals.append(e.result.name)
                await asyncio.sleep(2.0)
        if not flow.report("arm", bool(armed), f"{len(refusals)} refusals first" if refusals else ""):
            return

        try:
            await action.takeoff()
            up = await first(telemetry.subscribe_position_velocity_ned(), lambda p: p.position.down_m < -1.0, 40.0)
            if not flow.report("take off", up is not None, "" if up is None else f"down {up.position.down_m:.2f} m"):
                return
            await asyncio.sleep(2.0)  # let the take-off finish (PX4 holds, ArduCopter reaches its altitude)
        except Exception as e:  # noqa: BLE001
            flow.report("take off", False, repr(e))
            return

        try:
            start = await first(telemetry.subscribe_position_velocity_ned(), lambda _: True, 5.0)
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))  # a setpoint before start
            await offboard.start()
            await offboard.set_velocity_ned(VelocityNedYaw(1.0, 0.0, 0.0, 0.0))
            moved = await first(telemetry.subscribe_position_velocity_ned(),
                                lambda p: p.position.north_m > start.position.north_m + 1.5, 20.0)
            await offboard.set_velocity_ned(VelocityNedYaw(0.0, 0.0, 0.0, 0.0))
            await offboard.stop()
            flow.report("offboard north", moved is not None,
                        "" if moved is None else f"north {moved.position.north_m - start.position.north_m:.2f} m, "
                                                 f"{moved.velocity.north_m_s:.2f} m/s")
            if moved is None:
                return
        except Exception as e:  # noqa: BLE001
            flow.report("offboard north", False, repr(e))
            return

        try:
            await action.land()
            down = await first(telemetry.subscribe_in_air(), lambda a: not a, 60.0)
            flow.report("land", down is not None)
        except Exception as e:  # noqa: BLE001
            flow.report("land", False, repr(e))
            return

        disarmed = await first(telemetry.subscribe_armed(), lambda a: not a, 15.0)  # both stacks disarm on landing
        if disarmed is None:
            try:
                await action.disarm()
                disarmed = await first(telemetry.subscribe_armed(), lambda a: not a, 5.0)
            except Exception as e:  # noqa: BLE001
                flow.report("disarm", False, repr(e))
                return
        flow.report("disarm", disarmed is not None)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("url", help="MAVSDK connection URL, e.g. udpout://127.0.0.1:15760 or udpin://0.0.0.0:14540")
    ap.add_argument("--ready-timeout", type=float, default=90.0, help="wait for position and home (s)")
    args = ap.parse_args(argv)
    flow = Flow()
    try:
        asyncio.run(asyncio.wait_for(fly(args.url, args.ready_timeout, flow), args.ready_timeout * 2 + 120))
    except asyncio.TimeoutError:
        flow.report("timeout", False, "the flow ran out of time")
    return 0 if flow.passed == list(STEPS) else 1


if __name__ == "__main__":
    sys.exit(main())
