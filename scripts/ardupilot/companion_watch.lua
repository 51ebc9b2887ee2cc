-- companion_watch.lua: lands ArduCopter when the aeromanip companion dies.
--
-- Why: in GUIDED_NOGPS ArduCopter only levels the vehicle after
-- GUID_TIMEOUT without a setpoint and then hovers there until its battery
-- fails. This script watches the companion's HEARTBEAT (component
-- AMW_COMPID, 191 by default, of this vehicle's system id) and switches to
-- LAND when it has been silent for AMW_TIMEOUT seconds while the vehicle is
-- armed in GUIDED_NOGPS (2.5 s: the daemon's heartbeat comes at 1 Hz, so
-- two may be missed). Set GUID_TIMEOUT <= 0.5 s too: until then ArduCopter
-- flies the dead companion's last setpoint. The daemon reads AMW_ENABLE
-- and GUID_TIMEOUT at connect and warns
-- when it is missing (docs/usage.md, "Flying ArduPilot").
--
-- Install: SCR_ENABLE = 1, reboot; copy this file to APM/scripts/ on the SD
-- card (SITL: ./scripts/), and ArduPilot's
-- libraries/AP_Scripting/modules/MAVLink/ (mavlink_msgs.lua and
-- mavlink_msg_HEARTBEAT.lua) to APM/scripts/modules/MAVLink/; reboot.

local mavlink_msgs = require("MAVLink/mavlink_msgs")

local PARAM_KEY = 73 -- any table key unused by other scripts
local PREFIX = "AMW_"
local GUIDED_NOGPS = 20
local LAND = 9
local PERIOD_MS = 100

assert(param:add_table(PARAM_KEY, PREFIX, 3), "AMW: cannot add the parameter table")
assert(param:add_param(PARAM_KEY, 1, "ENABLE", 1), "AMW: cannot add AMW_ENABLE")
assert(param:add_param(PARAM_KEY, 2, "TIMEOUT", 2.5), "AMW: cannot add AMW_TIMEOUT")
assert(param:add_param(PARAM_KEY, 3, "COMPID", 191), "AMW: cannot add AMW_COMPID")

local enable = Parameter(PREFIX .. "ENABLE")
local timeout = Parameter(PREFIX .. "TIMEOUT")
local compid = Parameter(PREFIX .. "COMPID")
-- The vehicle's system id (SYSID_THISMAV; MAV_SYSID in newer firmware).
local function own_sysid()
  return param:get("SYSID_THISMAV") or param:get("MAV_SYSID") or 1
end

local HEARTBEAT = mavlink_msgs.get_msgid("HEARTBEAT")
local msg_map = { [HEARTBEAT] = "HEARTBEAT" }
mavlink.init(8, 1)
mavlink.register_rx_msgid(HEARTBEAT)

-- Only watched once heard: the companion may start after the FCU.
local last_seen_ms = nil
local landed_for_loss = false

local function update()
  while true do
    local raw = mavlink.receive_chan()
    if not raw then
      break
    end
    local m = mavlink_msgs.decode(raw, msg_map)
    if m and m.msgid == HEARTBEAT and m.sysid == own_sysid() and m.compid == compid:get() then
      last_seen_ms = millis()
      landed_for_loss = false
    end
  end
  if enable:get() < 0.5 or last_seen_ms == nil then
    return update, PERIOD_MS
  end
  local silent_s = (millis() - last_seen_ms):tofloat() * 0.001
  if silent_s > timeout:get() and arming:is_armed()
      and vehicle:get_mode() == GUIDED_NOGPS and not landed_for_loss then
    -- Latched only once the mode took: a refused switch is tried again.
    if vehicle:set_mode(LAND) then
      landed_for_loss = true
      gcs:send_text(2, string.format("AMW: companion lost %.1f s, LAND", silent_s))
    end
  end
  return update, PERIOD_MS
end

gcs:send_text(6, "AMW: companion watch running")
return update()
