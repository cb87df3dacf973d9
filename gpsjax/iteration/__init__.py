"""The GPS iteration on top of the core: config (static and traced fields), state,
phases (the boxes of thesis Figure 2 as public functions), algorithms (BADMM and MDGPS),
policy_inputs (what the policy sees beyond the system's observation), gps (the iteration
that runs the phases in order as one compiled program) and sharding (device placement).
Imports no MuJoCo and nothing of the run shell.
"""
