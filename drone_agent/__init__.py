"""Drone agents: the MAVLink flight stack (MPC, eq. 13) and active perception
(beliefs, eq. 10; viewpoint policy, eq. 11-12).  A drone is also a camera agent and runs
:mod:`camera_agent` on its own camera's frames.  Nothing here yet: the flight-stack and
active-perception issues build it on the tracking core."""
