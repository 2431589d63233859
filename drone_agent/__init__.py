"""Drone agents: the MAVLink flight link (``flight``), the low-level MPC of eq. (13)
(``mpc``) and the pilot that streams its setpoints (``pilot``), where to fly
(``viewpoints``: the centre-hover rule, the ``greedy`` baseline or the learned policy),
and ``agent``: one drone as a process, which flies and runs :mod:`camera_agent` on its
own camera's frames.  Active perception: beliefs by conflation (``beliefs``, eq. 10),
the viewpoint policy (``policy``, eq. 11-12), its batched training environment
(``training_env``) and PPO (``ppo``).  Classification and the policies fly in
`ommatidia run` (``services.perception``); the agent on the mesh still flies the
centre-hover rule or a planner's viewpoints."""
