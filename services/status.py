"""`ommatidia status`: the live agents (liveliness tokens) and their own account of
what they are doing (each agent's status queryable)."""

from __future__ import annotations

import json

from camera_agent.manager import refused_summary
from protocol import keys

from .mesh import MeshSettings, open_session


def agent_status(session, site: str | None, timeout: float) -> list[dict]:
    alive = [str(r.ok.key_expr) for r in session.liveliness().get(keys.all_agents(site),
                                                                   timeout=timeout)
             if r.ok is not None]
    rows = []
    for key in sorted(alive):
        info = {"id": keys.last_chunk(key), "site": key.split("/")[1], "role": "?"}
        for reply in session.get(key, timeout=timeout):
            if reply.ok is not None:
                try:
                    info.update(json.loads(reply.ok.payload.to_bytes()))
                except ValueError:
                    info["role"] = "unreadable status"
        rows.append(info)
    return rows


def print_status(settings: MeshSettings, site: str | None, timeout: float) -> int:
    session = open_session(settings)
    try:
        rows = agent_status(session, site, timeout)
    finally:
        session.close()
    if not rows:
        print("no live agents")
        return 0
    print(f"{'site':14s} {'agent':12s} {'role':10s} {'frame':>6s} {'cycle ms':>9s}  neighbours")
    for r in rows:
        print(f"{r['site']:14s} {r['id']:12s} {r.get('role', '?'):10s} {r.get('frame', -1):6d} "
              f"{r.get('cycle_ms', 0.0):9.2f}  {', '.join(r.get('neighbours', []))}"
              + (f"  refused: {text}" if (text := refused_summary(r.get("refused", {})))
                 else ""))
    return 0

