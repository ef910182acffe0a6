"""Reads a docker-compose file with PyYAML (the compose format is YAML) and prints what the deployment test
checks, as JSON: each service's image or build (context and Dockerfile, relative to the compose file's folder),
its command, its bind mounts (host path, container path), its profiles, its healthcheck's test, what it
depends on (name to condition), its published ports and its network mode, and the named volumes."""

import json
import sys

import yaml

with open(sys.argv[1]) as f:
    compose = yaml.safe_load(f)
services = {}
for name, service in compose["services"].items():
    build = service.get("build")
    mounts = []
    for volume in service.get("volumes", []):
        host, container = volume.split(":")[:2]
        mounts.append([host, container])
    depends = service.get("depends_on", {})
    if isinstance(depends, list):
        depends = {d: {"condition": "service_started"} for d in depends}
    services[name] = {
        "healthcheck": (service.get("healthcheck") or {}).get("test", []),
        "depends_on": {d: c.get("condition", "service_started") for d, c in depends.items()},
        "ports": [str(p) for p in service.get("ports", [])],
        "network_mode": service.get("network_mode"),
        "image": service.get("image"),
        "build": None if build is None else [build["context"], build["dockerfile"]],
        "command": service.get("command", []),
        "mounts": mounts,
        "profiles": service.get("profiles", []),
    }
print(json.dumps({"services": services, "volumes": sorted((compose.get("volumes") or {}).keys())}))
