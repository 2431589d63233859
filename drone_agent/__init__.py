"""Drone agents: the MAVLink flight link (``flight``), the low-level MPC of eq. (13)
(``mpc``) and the pilot that streams its setpoints (``pilot``), viewpoints from a rule
until the learned policy flies (``viewpoints``), and ``agent``: one drone as a process,
which flies and runs :mod:`camera_agent` on its own camera's frames.  Active perception:
beliefs by conflation (``beliefs``, eq. 10), the viewpoint policy (``policy``, eq. 11-12),
its batched training environment (``training_env``) and PPO (``ppo``); these are not yet
wired into the agent."""
