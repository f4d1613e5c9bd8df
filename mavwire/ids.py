"""MAVLink identities of an mqs swarm (docs/conventions.md): one copy for every process."""

#: the fusion center: its own system id, and MAV_COMP_ID_MISSIONPLANNER
GCS_SYSID = 250
GCS_COMPID = 190
#: every vehicle is sysid = agent id, component MAV_COMP_ID_AUTOPILOT1
VEHICLE_COMPID = 1
#: a SITL swarm's agents are sysids 1..N: below the fusion center's, so at most this many
MAX_SWARM_AGENTS = GCS_SYSID - 1
