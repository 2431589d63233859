"""Drone agents: the MAVLink flight link (``flight``), the low-level MPC of eq. (13)
(``mpc``) and the pilot that streams its setpoints (``pilot``), viewpoints until the
learned policy exists (``viewpoints``), and ``agent``: one drone as a process, which flies
and runs :mod:`camera_agent` on its own camera's frames.  Active perception (beliefs,
eq. 10; the viewpoint policy, eq. 11-12) is still to come."""
