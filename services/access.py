"""Zenoh access control for a site's mesh: each agent publishes only on its own keys and
receives only its possible neighbours'.

The router enforces it, knowing each client by its certificate's common name
(:mod:`services.certs`), with everything not allowed denied.  A rule is allowed in one
direction: *ingress* is what a client sends the router (its puts, its declarations),
*egress* what the router delivers to it.  So "cam1 may publish on ``tracks/cam1``"
is an ingress ``put`` rule, and "cam1 may read ``tracks/cam2``" is an ingress
``declare_subscriber`` plus an egress ``put`` rule.  A subscription on a wider key than
allowed (``tracks/*`` by a camera) is refused at the router: it sees only what the
agent's allowed subscriptions bring in.

Whom an agent may hear is fixed when the router starts, but drones move and so do
their links (sec. 6.1): the rules allow every link the site can ever have.  A static
camera: its graph neighbours, its static-baseline ring neighbours, and every drone
(any drone may become its closest); a drone: every camera and drone.  The services
hear what they must: the simulator the estimates (its pacing), the evaluator the
truth, estimates and tracks, the recorder and the live view (``view``) everything,
``status`` the agents' status.

Every agent may show its own liveliness token and answer status queries on its own
``agents/<id>`` key, and see the others' tokens (the simulator paces on them).
"""

from __future__ import annotations

from sim_bridge.site import Site

from protocol import keys

_PUBLISH = ["put", "delete"]


def possible_neighbours(site: Site) -> dict[str, list[str]]:
    """Every camera's and drone's neighbours over all positions of the drones and both
    graphs (the site's and its static baseline's ring)."""
    cams = [c.id for c in site.cameras]
    drones = [d.id for d in site.drones]
    edges = list(site.graph)
    if site.baseline_cameras:
        edges += site.static_baseline().graph
    out: dict[str, set[str]] = {c: set(drones) for c in cams}
    out.update({c.id: set() for c in site.baseline_cameras})
    out.update({d: set(cams) | set(drones) - {d} for d in drones})
    for a, b in edges:
        out[a].add(b)
        out[b].add(a)
    return {node: sorted(n) for node, n in out.items()}


def _rights(site: Site) -> dict[str, tuple[list[str], list[str]]]:
    """(keys it may publish on, keys it may read) of every identity but the router."""
    name = site.name
    drones = [d.id for d in site.drones]
    rights: dict[str, tuple[list[str], list[str]]] = {}
    for me, heard in possible_neighbours(site).items():
        publish = [keys.tracks(name, me), keys.estimates(name, me), keys.belief(name, me)]
        read = [keys.sensor(name, me), keys.control(name),
                *(keys.pose(name, d) for d in drones),
                *(keys.tracks(name, n) for n in heard), *(keys.belief(name, n) for n in heard)]
        if me in drones:
            publish.append(keys.pose(name, me))
            read.append(keys.viewpoint(name, me))
        rights[me] = publish, read
    rights["sim"] = ([keys.all_sensors(name), keys.truth(name), keys.control(name)],
                     [keys.all_estimates(name)])
    rights["evaluator"] = ([], [keys.truth(name), keys.all_estimates(name),
                                keys.all_tracks(name), keys.control(name)])
    rights["recorder"] = ([], [keys.everything(name)])
    rights["view"] = ([], [keys.everything(name)])
    rights["status"] = ([], [])
    return rights


def access_control(site: Site) -> dict:
    """The router's ``access_control`` configuration for this site."""
    rules: list[dict] = []
    subjects: list[dict] = []
    policies: list[dict] = []

    def rule(rule_id: str, messages: list[str], flow: str, key_exprs: list[str]) -> str:
        rules.append({"id": rule_id, "messages": messages, "flows": [flow],
                      "permission": "allow", "key_exprs": key_exprs})
        return rule_id

    everyone = keys.all_agents(site.name)
    presence = [rule("presence-in", ["declare_liveliness_subscriber", "liveliness_query"],
                     "ingress", [everyone]),
                rule("presence-out", ["liveliness_token", "reply"], "egress", [everyone]),
                # a publisher sends only once it knows someone listens, and the services
                # listen on wildcards (estimates/*): any key's listeners, not only its own
                rule("listeners", ["declare_subscriber"], "egress", [keys.everything(site.name)])]
    for me, (publish, read) in _rights(site).items():
        own = keys.agent(site.name, me)
        mine = [rule(f"{me}-own-in", ["liveliness_token", "declare_queryable", "reply"],
                     "ingress", [own]),
                # status asks every agent at once, on the wildcard
                rule(f"{me}-asked", ["query"], "egress", [everyone])]
        if publish:
            mine.append(rule(f"{me}-publish", _PUBLISH, "ingress", publish))
        if read:
            mine += [rule(f"{me}-subscribe", ["declare_subscriber"], "ingress", read),
                     rule(f"{me}-receive", _PUBLISH, "egress", read)]
        if me == "status":
            # it learns where the queryables are, so its query goes out at all
            mine += [rule("status-ask", ["query"], "ingress", [everyone]),
                     rule("status-answerers", ["declare_queryable"], "egress", [everyone])]
        subjects.append({"id": me, "cert_common_names": [me]})
        policies.append({"id": f"{me}-policy", "rules": presence + mine, "subjects": [me]})
    return {"enabled": True, "default_permission": "deny", "rules": rules,
            "subjects": subjects, "policies": policies}

