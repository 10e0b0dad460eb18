"""docker-compose.yml gives each container only its own role's files: no service can read another's secrets.

Checked from the compose file as data, then against what its setup command really writes:

- every service but setup runs as its role's own uid (parties.role_files.role_uid), distinct, never root; every
  service drops every capability (setup keeps only CHOWN), cannot gain privileges, has a read-only root
  filesystem and shares no namespace, device or volume of another's;
- each role's secrets volume is mounted by the setup (to fill it) and by that role's service alone, read-only;
  each data volume by one service; the setup's own volume (the CA key, every share) by the setup alone; the only
  bind mount is the public configuration, read-only;
- the setup command, run here, writes into each role's volume exactly parties.role_files' set, in which no file
  holds a secret of another role (compared by content against every secret of the full deployment: a party's
  key or share, a UAV's key, the CA key), and each role's config finds what it needs there: a party loads its
  identity and its share file from its volume alone, a node's config misses no file, the simulator has every
  vehicle's MAVLink key; as root, every file is the role's uid's, secrets mode 0400.
"""

from __future__ import annotations

import hashlib
import json
import os
import stat
import subprocess
from pathlib import Path

import pytest
import yaml

from parties.role_files import SIMULATOR, role_files, role_uid, roles, uav_model_files
from protocol.pki.deployment import PARTY_ROLES, load_deployment
from tests.system.test_compose import setup_command

ROOT = Path(__file__).resolve().parents[2]
COMPOSE = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
SERVICES = COMPOSE["services"]
SETUP = "setup"
ROLE_SERVICES = sorted(set(SERVICES) - {SETUP})
N_UAVS = int(SERVICES[SETUP]["command"][SERVICES[SETUP]["command"].index("--uavs") + 1])
CONFIG_BIND = ("./deploy/compose", "/etc/privswarm", "ro")


def _mounts(service: str) -> list[tuple[str, str, str]]:
    """(source, target, mode) of each of the service's volumes (short syntax: the file uses no other)."""
    out = []
    for v in SERVICES[service].get("volumes", []):
        assert isinstance(v, str), f"{service}: long-syntax volume {v!r}; extend this test"
        parts = v.split(":")
        out.append((parts[0], parts[1], parts[2] if len(parts) > 2 else "rw"))
    return out


def _named(source: str) -> bool:
    return not source.startswith((".", "/", "~"))


def test_the_services_are_the_roles_that_get_files():
    assert ROLE_SERVICES == sorted(roles(N_UAVS))


@pytest.mark.parametrize("name", sorted(SERVICES))
def test_every_container_is_locked_down(name):
    svc = SERVICES[name]
    assert svc.get("cap_drop") == ["ALL"], name
    assert svc.get("cap_add", []) == (["CHOWN"] if name == SETUP else []), name
    assert svc.get("read_only") is True, name
    assert "no-new-privileges:true" in svc.get("security_opt", []), name
    assert not svc.get("privileged"), name
    for key in ("pid", "ipc", "network_mode", "userns_mode", "uts", "devices", "volumes_from", "secrets",
                "configs"):
        assert key not in svc, f"{name}: {key}"
    assert [t.split(":")[0] for t in svc.get("tmpfs", [])] == ["/tmp"], name


def test_each_role_runs_as_its_own_uid():
    users = {name: SERVICES[name]["user"] for name in ROLE_SERVICES}
    for name, user in users.items():
        uid, gid = (int(x) for x in user.split(":"))
        assert uid == gid == role_uid(name) and uid != 0, (name, user)
    assert len(set(users.values())) == len(users)
    assert SERVICES[SETUP]["user"] == "0:0"  # to give each role its files; CHOWN is its only capability


def test_no_service_mounts_another_roles_volume():
    mounted: dict[str, list[tuple[str, str, str]]] = {}
    for name in SERVICES:
        for source, target, mode in _mounts(name):
            if _named(source):
                assert source in COMPOSE["volumes"], (name, source)
                mounted.setdefault(source, []).append((name, target, mode))
            else:
                assert name != SETUP and (source, target, mode) == CONFIG_BIND, (name, source, target, mode)
    for name in ROLE_SERVICES:
        named = sorted((s, t, m) for s, t, m in _mounts(name) if _named(s))
        expected = [(f"secrets-{name}", "/secrets", "ro")]
        if name.startswith("uav-") or name == SIMULATOR:
            expected.append((f"data-{name}", "/data", "rw"))
        assert named == sorted(expected), name
        assert mounted[f"secrets-{name}"] == [(SETUP, f"/roles/{name}", "rw"), (name, "/secrets", "ro")]
    assert mounted["setup-state"] == [(SETUP, "/setup", "rw")]  # the CA key and every share: setup's alone
    assert all(len(users) == 1 for vol, users in mounted.items() if vol.startswith("data-"))
    assert set(mounted) == set(COMPOSE["volumes"])


@pytest.fixture(scope="module")
def deployment(tmp_path_factory):
    """What the setup service writes: tmp/setup (its own state) and tmp/roles/<role> (each role's volume)."""
    tmp = tmp_path_factory.mktemp("compose-setup")
    done = subprocess.run(setup_command(tmp), capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr
    return tmp


def _files(root: Path) -> set[str]:
    return {str(p.relative_to(root)) for p in root.rglob("*") if p.is_file()}


def _digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_each_roles_volume_holds_its_own_files_and_no_secret_of_another(deployment):
    work, out = deployment / "setup", deployment / "roles"
    model = uav_model_files(work)
    owners: dict[str, set[str]] = {}  # a secret's content -> the roles that may hold it
    for role in roles(N_UAVS):
        for f in role_files(role, N_UAVS, model):
            if f.secret:
                owners.setdefault(_digest(work / f.path), set()).add(role)
    secrets_everywhere = {_digest(p) for p in work.rglob("*") if p.is_file() and
                          ("key" in p.name or p.suffix == ".safetensors")}
    assert _digest(work / "keys" / "ca-key.pem") in secrets_everywhere
    assert not owners.keys() - secrets_everywhere
    for role in roles(N_UAVS):
        expected = {f.path for f in role_files(role, N_UAVS, model)}
        assert _files(out / role) == expected, role
        for rel in expected:
            d = _digest(out / role / rel)
            if d in secrets_everywhere:  # a secret: one this role may hold, never the CA key
                assert role in owners.get(d, set()), (role, rel)
    for i, party in enumerate(PARTY_ROLES):  # a party's key and share are its own alone
        assert owners[_digest(work / "keys" / party / "key.pem")] == {party}
        assert owners[_digest(work / "shares" / f"party-{i}.safetensors")] == {party}
    for i in range(N_UAVS):
        assert owners[_digest(work / "keys" / f"uav-{i}" / "key.pem")] == {f"uav-{i}"}
        assert owners[_digest(work / "keys" / "mavlink" / f"uav-{i}.key")] == {f"uav-{i}", SIMULATOR}
    assert owners[_digest(work / "keys" / "swarm" / "swarm.key")] == {f"uav-{i}" for i in range(N_UAVS)}


@pytest.mark.skipif(os.geteuid() != 0, reason="--owners gives files away: root only")
def test_each_roles_files_are_its_uids_and_secrets_are_private(deployment):
    out = deployment / "roles"
    model = uav_model_files(deployment / "setup")
    for role in roles(N_UAVS):
        for f in role_files(role, N_UAVS, model):
            st = (out / role / f.path).stat()
            assert st.st_uid == role_uid(role), (role, f.path)
            assert stat.S_IMODE(st.st_mode) == (0o400 if f.secret else 0o444), (role, f.path)


def _in_volume(value: str, role: str, deployment: Path) -> Path:
    assert value.startswith(("/secrets/", "/data/")), value
    return deployment / "roles" / role / value[len("/secrets/"):] if value.startswith("/secrets/") else Path(value)


def test_each_roles_config_finds_what_it_needs_in_its_own_volume(deployment):
    from parties.generation import LoadedModel
    from uav_node.config import load_config as load_node_config
    from uav_node.config import missing_files

    party = json.loads((ROOT / "deploy" / "compose" / "party.json").read_text())
    for i, role in enumerate(PARTY_ROLES):
        keys = load_deployment(_in_volume(party["keys_dir"], role, deployment), verify=True, role=role)
        assert keys.cert_path(role).is_file() and keys.ca_key is None
        assert LoadedModel.load(_in_volume(party["model_shares"], role, deployment), i, None).shape is not None
    node = json.loads((ROOT / "deploy" / "compose" / "node.json").read_text())
    for i in range(N_UAVS):
        role = f"uav-{i}"
        moved = dict(node, key_dir=str(_in_volume(node["key_dir"], role, deployment)),
                     model_dir=str(_in_volume(node["model_dir"], role, deployment)),
                     log_dir=str(deployment / "logs"))
        path = deployment / f"node-{i}.json"
        path.write_text(json.dumps(moved))
        assert missing_files(load_node_config(path), i) == [], role
    sim = SERVICES[SIMULATOR]["command"]
    keys = _in_volume(sim[sim.index("--keys-dir") + 1] + "/", SIMULATOR, deployment)
    assert sorted(p.name for p in (keys / "mavlink").iterdir()) == [f"uav-{i}.key" for i in range(N_UAVS)]
