"""MAVSDK-Python (the native binding, as a user installs it from PyPI) as the
ground station, unmodified, against the daemon and the SITL: it must see a
healthy, armable vehicle, read and write the companion's integer and float
parameters, not take the end-effector for the vehicle, and fly the SITL FCU
with its own actions (arm, take off, land) through the daemon."""

import asyncio
import math
import time

from conftest import gcs_peer, mavutil, recv

# Installed by scripts/test (tests/requirements.txt): a missing one is a failure, not a skip.
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk
from mavsdk.asyncio.plugins.action import ActionAsync
from mavsdk.asyncio.plugins.param import ParamAsync
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.param import ParamError, ParamResult, ProtocolVersion

M = mavutil.mavlink


async def until(get, ok, timeout, what):
    """Poll `get()` until `ok(value)`; the last value on failure."""
    end = time.monotonic() + timeout
    value = None
    while time.monotonic() < end:
        value = await get()
        if ok(value):
            return value
        await asyncio.sleep(0.2)
    raise AssertionError(f"{what}: not within {timeout} s (last: {value})")


async def next_update(subscription, timeout):
    """The next value of an async generator, or None within `timeout`."""
    try:
        return await asyncio.wait_for(subscription.__anext__(), timeout)
    except asyncio.TimeoutError:
        return None
    finally:
        await subscription.aclose()


async def session(rig):
    config = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(config) as sdk:
        await sdk.add_any_connection(f"udpin://127.0.0.1:{rig.gcs_port}")
        system = await sdk.first_autopilot(timeout_s=30.0)
        assert system is not None, "MAVSDK found no autopilot through the daemon"
        telemetry = TelemetryAsync(system)

        # Healthy and armable, as MAVSDK computes it from SYS_STATUS and HOME_POSITION.
        health = await until(telemetry.health, lambda h: h.is_armable and h.is_home_position_ok, 30, "health")
        for flag in ("is_gyrometer_calibration_ok", "is_accelerometer_calibration_ok",
                     "is_magnetometer_calibration_ok", "is_local_position_ok",
                     "is_global_position_ok", "is_home_position_ok", "is_armable"):
            assert getattr(health, flag), (flag, health)

        # The companion's parameters: integers bytewise (a PX4 vehicle), floats.
        await until(system.component_ids, lambda ids: 191 in ids, 10, "the companion among the components")
        param = ParamAsync(system)
        try:
            await param.select_component(191, ProtocolVersion.V1)
        except ParamError as e:
            # MAVSDK's ParamImpl::select_component sets the component and then
            # returns Result::Unknown whatever happened; the binding raises it.
            assert e.result == ParamResult.UNKNOWN, e
        assert await param.get_param_int("FS_ACTION") in (0, 1)
        await param.set_param_int("FS_ACTION", 0)
        assert await param.get_param_int("FS_ACTION") == 0
        await param.set_param_int("FS_ACTION", 1)
        assert await param.get_param_int("FS_ACTION") == 1
        before = await param.get_param_float("FS_LINK_TO")
        await param.set_param_float("FS_LINK_TO", 0.7)
        assert math.isclose(await param.get_param_float("FS_LINK_TO"), 0.7, rel_tol=1e-6)
        assert before != 0.7

        # The vehicle's state is the FCU's: no odometry from anyone (the
        # end-effector goes as DEBUG_FLOAT_ARRAY, which MAVSDK leaves alone),
        # while the FCU's own position comes through.
        assert await next_update(telemetry.subscribe_odometry(), 3.0) is None, "MAVSDK took an ODOMETRY"
        assert await next_update(telemetry.subscribe_position_velocity_ned(), 10.0) is not None

        # Its own actions, on the SITL's FCU through the daemon.
        action = ActionAsync(system)
        await action.arm()
        await until(telemetry.armed, bool, 10, "armed")
        await action.takeoff()
        await until(telemetry.in_air, bool, 20, "in the air")
        pos = await until(telemetry.position, lambda p: p.relative_altitude_m > 2.2, 40, "at take-off altitude")
        assert pos.relative_altitude_m < 3.0, pos
        await action.land()
        await until(telemetry.armed, lambda a: not a, 90, "landed and disarmed")


def test_mavsdk_sees_a_healthy_vehicle_reads_and_writes_parameters_and_flies_it(rig_factory):
    rig = rig_factory()
    rig.start_sitl()
    rig.start_daemon()
    asyncio.run(asyncio.wait_for(session(rig), 300))
    assert "panicked" not in rig.daemon.text()
