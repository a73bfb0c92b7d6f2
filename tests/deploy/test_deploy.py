"""Deployment files: docker-compose.yml, deploy/Dockerfile.*, deploy/k8s/*.yaml.

Offline and fast. What is checked, and against what:
- Kubernetes manifests: the Kubernetes OpenAPI schemas that kubernetes-validate ships (strict mode,
  so unknown fields fail), for the oldest (>= 1.28) and the newest version it ships; the output of
  `kubectl kustomize` too when kubectl is installed; plus invariants the schema cannot see (probes,
  ports, selectors, resources, grace periods, autoscaler targets, ConfigMap/Secret references).
- docker-compose.yml: the Compose Specification JSON schema vendored in deploy/compose-spec/ (from
  PyPI's docker-compose 1.29.2, hash-checked), explicit structure checks, and `docker compose config
  -q` (or docker-compose v1) when one is installed.
- Dockerfiles: parsed instruction by instruction (base, USER, EXPOSE, HEALTHCHECK, CMD, extras).
- Security and durability as deployed: the Redis password is required and the same in Redis and
  every HIMO_REDIS_URL (compose interpolation / Kubernetes Secret and $(VAR) expansion, resolved
  here as the tools do), no secret in the ConfigMap, compose.env or the images, NetworkPolicies
  (who reaches which pod on which port), appendfsync always as in the recovery tests'
  services/devcluster.py, maxmemory + noeviction, visibility timeout > task time limit + margin
  wherever both are set, and the recovery bound deploy/README.md states.
- The probe one-liners are run for real (ready file fresh / stale / missing; /healthz 200 / 503 /
  down), and Redis' command line is run with the local redis-server when there is one (password
  enforced, config read back, a queued item survives a restart, the deployed URL connects).
No Docker engine is needed: no image is built and no container started.
"""
from __future__ import annotations

import copy
import hashlib
import http.server
import json
import os
import re
import shutil
import socket
import subprocess
import sys
import threading
import time
from pathlib import Path
from urllib.parse import urlsplit

import jsonschema
import pytest
import yaml

import kubernetes_validate  # in the `test` extra of pyproject.toml: a missing install is a failure

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
COMPOSE_FILE = ROOT / "docker-compose.yml"
COMPOSE_ENV = DEPLOY / "compose.env"
COMPOSE_SCHEMA = DEPLOY / "compose-spec" / "compose_spec.json"
COMPOSE_SCHEMA_SHA256 = "0dc04bd346dcfee1b1419628fff79937bbf076925f298f272a2b490e2b112bac"

# Files of deploy/k8s that kustomization.yaml must NOT list, and why.
NOT_IN_KUSTOMIZATION = {
    "secret-example.yaml": "placeholder API keys, Redis password, gRPC certificate; the operator creates the Secrets",
    "keda-scaledobject.yaml": "needs the KEDA CRDs",
}
# Kinds that have no schema in kubernetes-validate, and why.
NO_K8S_SCHEMA = {
    ("kustomize.config.k8s.io/v1beta1", "Kustomization"): "kustomize's own file, not an API object",
    ("keda.sh/v1alpha1", "ScaledObject"): "KEDA CRD, not part of the Kubernetes OpenAPI schemas",
    ("keda.sh/v1alpha1", "TriggerAuthentication"): "KEDA CRD, not part of the Kubernetes OpenAPI schemas",
}
API_PORT, GRPC_PORT, OPS_PORT = 8000, 50051, 9090
REDIS_PORT = 6379
HIMO_UID = 10001
# The Redis password: a required compose variable, and the key of the Kubernetes Secret himo-redis.
REDIS_PW = "HIMO_REDIS_PASSWORD"
REDIS_SECRET = ("himo-redis", REDIS_PW)
# Workloads that talk to Redis (and only these may reach it).
REDIS_CLIENTS = {"himo-api", "himo-grpc", "himo-worker", "himo-worker-gpu"}
COMPOSE_REDIS_CLIENTS = ("api", "worker", "worker-gpu")
# As deployed (deploy/README.md states the resulting recovery bound): a SIGKILLed worker's stage is
# redelivered once older than the visibility timeout, found by a sweep every restore interval.
DEPLOYED_TIME_LIMIT_S, DEPLOYED_VISIBILITY_S, DEPLOYED_RESTORE_S = 240, 300, 10
VISIBILITY_MARGIN_S = 30   # visibility timeout >= task time limit + this (Celery's Redis transport rule)
# Keys of the ConfigMap that compose.env does not have, and the other way round, and why.
K8S_ONLY_SETTINGS = {"HIMO_GRPC_TLS_CERT", "HIMO_GRPC_TLS_KEY"}   # the Secret volume of grpc.yaml
COMPOSE_ONLY_SETTINGS = {"HIMO_DATA_ROOTS": "/data"}               # ./data is mounted at /data
SECRET_NAME = re.compile(r"PASSWORD|SECRET|TOKEN|API_KEYS|REDISCLI_AUTH")


# --------------------------------------------------------------------------- helpers

def _k8s_files() -> list[Path]:
    return sorted(p for p in K8S.iterdir() if p.suffix in (".yaml", ".yml"))


def _load_docs(path: Path) -> list[dict]:
    with path.open() as f:
        return [d for d in yaml.safe_load_all(f) if d]


ALL_DOCS = [(p.name, d) for p in _k8s_files() for d in _load_docs(p)]


def _doc_id(name: str, doc: dict) -> str:
    return f"{name}:{doc.get('kind')}/{doc.get('metadata', {}).get('name')}"


def _find(kind: str, name: str) -> dict:
    hits = [d for _, d in ALL_DOCS if d.get("kind") == kind and d["metadata"]["name"] == name]
    assert len(hits) == 1, f"expected exactly one {kind}/{name}, found {len(hits)}"
    return hits[0]


def _workloads() -> list[dict]:
    return [d for _, d in ALL_DOCS if d.get("kind") in ("Deployment", "StatefulSet")]


def _containers(workload: dict) -> list[dict]:
    spec = workload["spec"]["template"]["spec"]
    return spec.get("initContainers", []) + spec["containers"]


def _container(workload: dict, name: str | None = None) -> dict:
    cs = workload["spec"]["template"]["spec"]["containers"]
    return cs[0] if name is None else next(c for c in cs if c["name"] == name)


def _argv(container: dict) -> list[str]:
    return list(container.get("command", [])) + list(container.get("args", []))


def _flag(argv: list[str], flag: str) -> str:
    assert flag in argv, f"{flag} missing from {argv}"
    return argv[argv.index(flag) + 1]


def _configmap() -> dict:
    return _find("ConfigMap", "himo-config")["data"]


def _port_number(container: dict, port) -> int:
    if isinstance(port, int):
        return port
    named = {p["name"]: p["containerPort"] for p in container.get("ports", []) if "name" in p}
    assert port in named, f"named port {port!r} is not a port of container {container['name']}"
    return named[port]


def _k8s_versions() -> list[str]:
    from kubernetes_validate.utils import all_versions  # not re-exported by the package

    def mm(v: str) -> tuple[int, int]:
        return tuple(int(x) for x in v.split(".")[:2])

    shipped = [v for v in all_versions() if mm(v) >= (1, 28)]
    assert shipped, "kubernetes-validate ships no schema for Kubernetes >= 1.28"
    return sorted({shipped[0], shipped[-1]}, key=mm)


K8S_VERSIONS = _k8s_versions()

_CPU = {"m": 1e-3}
_MEM = {"Ki": 2**10, "Mi": 2**20, "Gi": 2**30, "Ti": 2**40, "k": 1e3, "M": 1e6, "G": 1e9, "T": 1e12}


def _quantity(value, units: dict) -> float:
    m = re.fullmatch(r"([0-9.]+)([A-Za-z]*)", str(value))
    assert m, f"bad quantity {value!r}"
    num, unit = m.groups()
    assert unit == "" or unit in units, f"unknown unit in {value!r}"
    return float(num) * units.get(unit, 1)


def _duration_s(value: str) -> float:
    total, rest = 0.0, str(value)
    for num, unit in re.findall(r"([0-9.]+)(h|ms|m|s|us)", rest):
        total += float(num) * {"h": 3600, "m": 60, "s": 1, "ms": 1e-3, "us": 1e-6}[unit]
    assert total > 0, f"bad duration {value!r}"
    return total


def _env_file(path: Path) -> dict[str, str]:
    out = {}
    for line in path.read_text().splitlines():
        line = line.strip()
        if line and not line.startswith("#"):
            key, _, value = line.partition("=")
            out[key.strip()] = value.strip()
    return out


def _compose() -> dict:
    with COMPOSE_FILE.open() as f:
        return yaml.safe_load(f)


def _dockerfile(name: str) -> list[tuple[str, str]]:
    """(INSTRUCTION, rest) pairs: continuation lines joined, comment lines dropped."""
    out, buf = [], ""
    for raw in (DEPLOY / name).read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith("#"):
            continue
        if line.endswith("\\"):
            buf += line[:-1] + " "
            continue
        buf += line
        word, _, rest = buf.partition(" ")
        out.append((word.upper(), rest.strip()))
        buf = ""
    return out


def _instr(df: list[tuple[str, str]], word: str) -> list[str]:
    return [rest for w, rest in df if w == word]


def _healthcheck_cmd(df) -> list[str]:
    (hc,) = _instr(df, "HEALTHCHECK")
    return json.loads(hc[hc.index("CMD ") + 4:])


def _pyproject() -> dict:
    with (ROOT / "pyproject.toml").open("rb") as f:
        return tomllib.load(f)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class _Unset(Exception):
    """A required compose variable (${VAR:?msg}) is unset or empty: compose refuses to start."""


_COMPOSE_VAR = re.compile(r"\$(?:(\$)|\{(\w+)(?:(:?[-?])([^}]*))?\}|(\w+))")


def _interpolate(value: str, env: dict[str, str]) -> str:
    """Compose's variable interpolation: $$, $VAR, ${VAR}, ${VAR:-def}, ${VAR-def}, ${VAR:?err}, ${VAR?err}."""
    def sub(m: re.Match) -> str:
        dollar, name, op, arg, bare = m.groups()
        if dollar:
            return "$"
        name = name or bare
        v = env.get(name)
        if op in (":?", "?") and (v is None or (op == ":?" and v == "")):
            raise _Unset(f"{name}: {arg}")
        if op in (":-", "-") and (v is None or (op == ":-" and v == "")):
            return arg
        return v or ""
    return _COMPOSE_VAR.sub(sub, value)


def _render(obj, env: dict[str, str]):
    if isinstance(obj, str):
        return _interpolate(obj, env)
    if isinstance(obj, list):
        return [_render(x, env) for x in obj]
    if isinstance(obj, dict):
        return {k: _render(v, env) for k, v in obj.items()}
    return obj


def _strings(obj):
    if isinstance(obj, str):
        yield obj
    elif isinstance(obj, list):
        for x in obj:
            yield from _strings(x)
    elif isinstance(obj, dict):
        for k, v in obj.items():
            yield from _strings(k)
            yield from _strings(v)


def _compose_service_env(svc: dict) -> dict[str, str | None]:
    """What a compose service's container gets: its env_file, then `environment` (which wins)."""
    env: dict[str, str | None] = {}
    if "env_file" in svc:
        files = svc["env_file"] if isinstance(svc["env_file"], list) else [svc["env_file"]]
        for f in files:
            env.update(_env_file(ROOT / f))
    e = svc.get("environment", {})
    if isinstance(e, list):
        e = dict((x.split("=", 1) + [None])[:2] for x in e)
    env.update(e)
    return env


_K8S_VAR = re.compile(r"\$\((\w+)\)")


def _k8s_env(container: dict, secret_values: dict[tuple[str, str], str]) -> dict[str, str]:
    """A container's environment as the kubelet builds it: envFrom, then env in order, with $(VAR)
    expanded from variables defined before (an undefined reference stays literally, as in Kubernetes)."""
    cms = {d["metadata"]["name"]: d["data"] for _, d in ALL_DOCS if d["kind"] == "ConfigMap"}
    env: dict[str, str] = {}
    for src in container.get("envFrom", []):
        env.update(cms[src["configMapRef"]["name"]])

    def expand(v: str) -> str:
        return _K8S_VAR.sub(lambda m: env.get(m.group(1), m.group(0)), v)

    for e in container.get("env", []):
        if "value" in e:
            env[e["name"]] = expand(e["value"])
        elif "secretKeyRef" in e.get("valueFrom", {}):
            ref = e["valueFrom"]["secretKeyRef"]
            env[e["name"]] = secret_values.get((ref["name"], ref["key"]), f"<{ref['name']}/{ref['key']}>")
    return env


def _k8s_args(container: dict, env: dict[str, str]) -> list[str]:
    return [_K8S_VAR.sub(lambda m: env.get(m.group(1), m.group(0)), a) for a in _argv(container)]


def _secret_sources(container: dict) -> dict[str, tuple[str, str]]:
    """env name -> (Secret, key) for the container's secretKeyRef variables."""
    out = {}
    for e in container.get("env", []):
        ref = e.get("valueFrom", {}).get("secretKeyRef")
        if ref:
            out[e["name"]] = (ref["name"], ref["key"])
    return out


def _example_secrets() -> dict[str, dict]:
    return {d["metadata"]["name"]: d for _, d in ALL_DOCS if d["kind"] == "Secret"}


def _label_selects(selector: dict, labels: dict) -> bool:
    for k, v in selector.get("matchLabels", {}).items():
        if labels.get(k) != v:
            return False
    for e in selector.get("matchExpressions", []):
        key, op, values = e["key"], e["operator"], e.get("values", [])
        if op == "In" and labels.get(key) not in values:
            return False
        if op == "NotIn" and key in labels and labels[key] in values:
            return False
        if op == "Exists" and key not in labels:
            return False
        if op == "DoesNotExist" and key in labels:
            return False
    return True


ANYONE = "*"


def _ingress_sources(policies: list[dict], workload: dict, port: int) -> set[str]:
    """Who may open a TCP connection to `workload`'s pods on `port` under `policies` (one namespace):
    the names of the workloads whose pods may, or ANYONE (no policy isolates the pods, a rule without
    `from`, an ipBlock or a namespaceSelector: sources outside this namespace's workloads)."""
    labels = workload["spec"]["template"]["metadata"]["labels"]
    container_ports = {p.get("name"): p["containerPort"] for c in _containers(workload) for p in c.get("ports", [])}
    selecting = [p for p in policies if p["kind"] == "NetworkPolicy"
                 and "Ingress" in p["spec"].get("policyTypes", ["Ingress"])
                 and _label_selects(p["spec"]["podSelector"], labels)]
    if not selecting:
        return {ANYONE}
    allowed: set[str] = set()
    for pol in selecting:
        for rule in pol["spec"].get("ingress", []):
            ports = rule.get("ports")
            if ports and not any(
                    pp.get("protocol", "TCP") == "TCP" and (
                        "port" not in pp
                        or (pp["port"] if isinstance(pp["port"], int) else container_ports.get(pp["port"])) == port
                        or (isinstance(pp["port"], int) and pp["port"] <= port <= pp.get("endPort", pp["port"])))
                    for pp in ports):
                continue
            peers = rule.get("from")
            if not peers:
                return {ANYONE}
            for peer in peers:
                if "ipBlock" in peer or "namespaceSelector" in peer or "podSelector" not in peer:
                    allowed.add(ANYONE)
                    continue
                allowed |= {w["metadata"]["name"] for w in _workloads()
                            if _label_selects(peer["podSelector"], w["spec"]["template"]["metadata"]["labels"])}
    return allowed


def _kustomized_docs() -> list[dict]:
    listed = yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"]
    return [d for p in listed for d in _load_docs(K8S / p)]


def _devcluster_redis_argv() -> list[str]:
    """The redis-server persistence/eviction options the recovery tests run with (services/devcluster.py),
    as an argv of "--opt", "value" pairs read from its source (each must appear with one value only)."""
    src = (ROOT / "services" / "devcluster.py").read_text()
    argv = []
    for opt in ("--appendonly", "--appendfsync", "--maxmemory-policy", "--auto-aof-rewrite-min-size"):
        values = set(re.findall(r'"' + opt + r'"\s*,\s*"([^"]*)"', src))
        assert len(values) == 1, f"services/devcluster.py: cannot tell its Redis {opt} ({values or 'none'})"
        argv += [opt, values.pop()]
    return argv


# --------------------------------------------------------------------------- Kubernetes: schemas

@pytest.mark.parametrize("version", K8S_VERSIONS)
@pytest.mark.parametrize("name,doc", ALL_DOCS, ids=[_doc_id(n, d) for n, d in ALL_DOCS])
def test_k8s_manifest_matches_openapi_schema(name, doc, version):
    key = (doc.get("apiVersion"), doc.get("kind"))
    if key in NO_K8S_SCHEMA:
        pytest.skip(f"{key[1]}: {NO_K8S_SCHEMA[key]}")
    try:
        checked = kubernetes_validate.validate(doc, version, strict=True)
    except kubernetes_validate.ValidationError as e:
        path = ".".join(str(p) for p in e.path)
        pytest.fail(f"{_doc_id(name, doc)} against {version}: {path}: {e.message}")
    assert checked == ".".join(version.split(".")[:2]), f"validated against {checked}, not {version}"


def test_schema_validation_is_not_vacuous():
    """The same validator call rejects an unknown field and a wrong type in a real manifest."""
    api = _find("Deployment", "himo-api")
    kubernetes_validate.validate(api, K8S_VERSIONS[-1], strict=True)
    typo = copy.deepcopy(api)
    typo["spec"]["template"]["spec"]["containers"][0]["livenessProbe"]["httpGett"] = {"path": "/x"}
    wrong_type = copy.deepcopy(api)
    wrong_type["spec"]["replicas"] = "two"
    for bad in (typo, wrong_type):
        with pytest.raises(kubernetes_validate.ValidationError):
            kubernetes_validate.validate(bad, K8S_VERSIONS[-1], strict=True)


def test_every_k8s_doc_is_known_and_namespace_agnostic():
    for name, doc in ALL_DOCS:
        assert "apiVersion" in doc and "kind" in doc, name
        assert "namespace" not in doc.get("metadata", {}), f"{_doc_id(name, doc)} pins a namespace"
        assert "namespace" not in doc, f"{name}: set the namespace with -n or kustomize, not here"


# --------------------------------------------------------------------------- Kubernetes: kustomize

def test_kustomization_lists_every_manifest():
    kust = yaml.safe_load((K8S / "kustomization.yaml").read_text())
    assert kust["kind"] == "Kustomization"
    listed = kust["resources"]
    assert len(listed) == len(set(listed)), "a resource is listed twice"
    files = {p.name for p in _k8s_files()} - {"kustomization.yaml"}
    assert set(NOT_IN_KUSTOMIZATION) <= files, "an excluded file no longer exists: update the test"
    assert set(listed) == files - set(NOT_IN_KUSTOMIZATION), (
        f"unlisted: {sorted(files - set(NOT_IN_KUSTOMIZATION) - set(listed))}, "
        f"missing: {sorted(set(listed) - files)}")
    text = (K8S / "kustomization.yaml").read_text()
    for excluded in NOT_IN_KUSTOMIZATION:
        assert excluded in text, f"kustomization.yaml should say why {excluded} is not listed"
    image_names = {i["name"] for i in kust.get("images", [])}
    used = {c["image"].rsplit(":", 1)[0] for w in _workloads() for c in _containers(w)}
    assert image_names <= used, f"kustomization images not used by any container: {image_names - used}"
    assert {n for n in used if n.startswith("himo-")} <= image_names, "a himo image cannot be retagged"


def test_kubectl_kustomize_renders_valid_manifests():
    kubectl = shutil.which("kubectl")
    if not kubectl:
        pytest.skip("kubectl not installed: kustomize build not exercised")
    out = subprocess.run([kubectl, "kustomize", str(K8S)], capture_output=True, text=True, timeout=60)
    assert out.returncode == 0, out.stderr
    rendered = [d for d in yaml.safe_load_all(out.stdout) if d]
    expected = [d for p in yaml.safe_load((K8S / "kustomization.yaml").read_text())["resources"]
                for d in _load_docs(K8S / p)]
    assert sorted((d["kind"], d["metadata"]["name"]) for d in rendered) == \
        sorted((d["kind"], d["metadata"]["name"]) for d in expected)
    for doc in rendered:
        kubernetes_validate.validate(doc, K8S_VERSIONS[-1], strict=True)
        assert doc["metadata"]["labels"]["app.kubernetes.io/part-of"] == "himo"
        if doc["kind"] in ("Deployment", "StatefulSet"):  # includeSelectors: false kept selectors
            assert "app.kubernetes.io/part-of" not in doc["spec"]["selector"]["matchLabels"]


# --------------------------------------------------------------------------- Kubernetes: invariants

def test_workload_selectors_match_templates_and_are_disjoint():
    workloads = _workloads()
    for w in workloads:
        sel = w["spec"]["selector"]["matchLabels"]
        labels = w["spec"]["template"]["metadata"]["labels"]
        assert sel.items() <= labels.items(), f"{w['metadata']['name']}: selector does not match its pods"
    for a in workloads:
        for b in workloads:
            if a is not b:
                sel = a["spec"]["selector"]["matchLabels"]
                assert not sel.items() <= b["spec"]["template"]["metadata"]["labels"].items(), (
                    f"{a['metadata']['name']}'s selector also selects {b['metadata']['name']}'s pods")


def test_services_select_exactly_their_workload_and_ports_exist():
    expected = {"himo-api": "himo-api", "himo-grpc": "himo-grpc", "redis": "redis", "redis-headless": "redis"}
    services = [d for _, d in ALL_DOCS if d["kind"] == "Service"]
    assert {s["metadata"]["name"] for s in services} == set(expected)
    for svc in services:
        sel = svc["spec"]["selector"]
        matched = [w for w in _workloads() if sel.items() <= w["spec"]["template"]["metadata"]["labels"].items()]
        assert [w["metadata"]["name"] for w in matched] == [expected[svc["metadata"]["name"]]], svc["metadata"]["name"]
        container = _container(matched[0])
        for port in svc["spec"]["ports"]:
            _port_number(container, port.get("targetPort", port["port"]))
    sts = _find("StatefulSet", "redis")
    headless = _find("Service", sts["spec"]["serviceName"])
    assert headless["spec"].get("clusterIP") == "None", "a StatefulSet's governing Service is headless"
    api_svc = {p["name"]: p for p in _find("Service", "himo-api")["spec"]["ports"]}
    assert set(api_svc) == {"http"} and api_svc["http"]["port"] == API_PORT
    grpc_svc = {p["name"]: p for p in _find("Service", "himo-grpc")["spec"]["ports"]}
    assert set(grpc_svc) == {"grpc"} and grpc_svc["grpc"]["port"] == GRPC_PORT


def test_every_container_has_requests_and_limits():
    for w in _workloads():
        for c in _containers(w):
            where = f"{w['metadata']['name']}/{c['name']}"
            res = c.get("resources", {})
            for kind in ("requests", "limits"):
                for r in ("cpu", "memory"):
                    assert r in res.get(kind, {}), f"{where}: no {kind}.{r}"
            assert _quantity(res["requests"]["cpu"], _CPU) <= _quantity(res["limits"]["cpu"], _CPU), where
            assert _quantity(res["requests"]["memory"], _MEM) <= _quantity(res["limits"]["memory"], _MEM), where


def test_pods_run_non_root_and_locked_down():
    for w in _workloads():
        pod = w["spec"]["template"]["spec"]
        name = w["metadata"]["name"]
        assert pod["securityContext"]["runAsNonRoot"] is True, name
        assert pod["securityContext"].get("runAsUser", 0) != 0, name
        assert pod.get("automountServiceAccountToken") is False, name
        for c in _containers(w):
            sc = c["securityContext"]
            assert sc["allowPrivilegeEscalation"] is False, name
            assert sc["capabilities"]["drop"] == ["ALL"], name
            if sc.get("readOnlyRootFilesystem"):
                mounts = {m["mountPath"] for m in c.get("volumeMounts", [])}
                if c["image"].startswith("himo-"):
                    assert "/tmp" in mounts, f"{name}: read-only root needs a writable /tmp (ready file, caches)"
            if c["image"].startswith("himo-"):
                assert pod["securityContext"]["runAsUser"] == HIMO_UID, f"{name}: uid of the Dockerfiles' USER"


def test_api_probes_ports_and_command():
    api = _find("Deployment", "himo-api")
    c = _container(api, "api")
    argv = _argv(c)
    assert argv[:2] == ["himo", "serve"]
    # gRPC is its own Deployment (grpc.yaml): the API process only decodes, enqueues and answers
    assert int(_flag(argv, "--port")) == API_PORT and int(_flag(argv, "--grpc-port")) == -1
    assert _flag(argv, "--host") == "0.0.0.0"
    assert {p["containerPort"] for p in c["ports"]} == {API_PORT}
    expected = {"livenessProbe": "/healthz", "readinessProbe": "/readyz", "startupProbe": "/healthz"}
    for probe, path in expected.items():
        get = c[probe]["httpGet"]
        assert get["path"] == path, probe
        assert _port_number(c, get["port"]) == API_PORT, f"{probe} is not on the HTTP port"
    assert api["spec"]["replicas"] >= 2, "the PDB needs more than one API pod"
    # env: the ConfigMap and the API keys from a Secret
    assert {"configMapRef": {"name": "himo-config"}} in c["envFrom"]
    keys = next(e for e in c["env"] if e["name"] == "HIMO_API_KEYS")
    ref = keys["valueFrom"]["secretKeyRef"]
    example = _find("Secret", ref["name"])
    assert ref["key"] in example["stringData"]
    assert "REPLACE-ME" in example["stringData"][ref["key"]], "the example Secret must hold an obvious placeholder"
    assert "--redis-url" not in argv, "the Redis URL carries the password: env HIMO_REDIS_URL, not argv"
    assert "HIMO_REDIS_URL" in {e["name"] for e in c["env"]} and "HIMO_REDIS_URL" not in _configmap()


def test_api_pdb_selects_the_api_and_allows_a_disruption():
    pdb = _find("PodDisruptionBudget", "himo-api")
    api = _find("Deployment", "himo-api")
    assert pdb["spec"]["selector"]["matchLabels"] == api["spec"]["selector"]["matchLabels"]
    assert 1 <= pdb["spec"]["minAvailable"] < api["spec"]["replicas"]


def test_grpc_deployment_streams_resume_anywhere_and_scale_on_open_streams():
    """grpc.yaml: `himo serve --no-rest` with its sessions in Redis (any pod resumes a stream),
    probes on the ops port's HTTP (the gRPC port is TLS), a Service on 50051, a PDB, and an HPA on
    the gauge the ops port really exports (services/grpc/ops.py)."""
    d = _find("Deployment", "himo-grpc")
    c = _container(d, "grpc")
    argv = _argv(c)
    assert argv[:3] == ["himo", "serve", "--no-rest"]
    assert int(_flag(argv, "--grpc-port")) == GRPC_PORT and int(_flag(argv, "--ops-port")) == OPS_PORT
    assert _flag(argv, "--host") == "0.0.0.0" and "--redis-url" not in argv
    assert {p["name"]: p["containerPort"] for p in c["ports"]} == {"grpc": GRPC_PORT, "ops": OPS_PORT}
    env = {e["name"]: e for e in c["env"]}
    assert env["HIMO_GRPC_SESSIONS"]["value"] == "redis" and "HIMO_REDIS_URL" in env
    assert "HIMO_REDIS_URL" not in _configmap()
    for probe, path in {"livenessProbe": "/healthz", "readinessProbe": "/readyz", "startupProbe": "/healthz"}.items():
        get = c[probe]["httpGet"]
        assert get["path"] == path and _port_number(c, get["port"]) == OPS_PORT, probe
    grace = float(_flag(argv, "--grace"))
    assert d["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] > grace + 5, "drain must finish"
    assert "replicas" not in d["spec"], "the HPA owns the replica count"
    pdb = _find("PodDisruptionBudget", "himo-grpc")
    assert pdb["spec"]["selector"]["matchLabels"] == d["spec"]["selector"]["matchLabels"]
    hpa = _find("HorizontalPodAutoscaler", "himo-grpc")
    assert hpa["spec"]["scaleTargetRef"] == {"apiVersion": "apps/v1", "kind": "Deployment", "name": "himo-grpc"}
    assert 2 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"], "a PDB of 1 needs 2 pods"
    (metric,) = hpa["spec"]["metrics"]
    name = metric["pods"]["metric"]["name"]
    assert metric["type"] == "Pods" and name == "himo_grpc_active_streams"
    assert f'"{name}"' in (ROOT / "services" / "grpc" / "ops.py").read_text(), "the ops port exports it"
    assert d["spec"]["template"]["metadata"]["annotations"]["prometheus.io/port"] == str(OPS_PORT)


def _ready_probe_code(container: dict, probe: str) -> tuple[str, str]:
    cmd = container[probe]["exec"]["command"]
    assert cmd[:2] == ["python", "-c"] and len(cmd) == 4, f"{probe}: {cmd}"
    return cmd[2], cmd[3]


@pytest.mark.parametrize("name", ["himo-worker", "himo-worker-gpu"])
def test_workers_command_probes_and_grace(name):
    w = _find("Deployment", name)
    c = _container(w, "worker")
    argv = _argv(c)
    assert argv[:2] == ["himo", "worker"]
    queues = _flag(argv, "--queues").split(",")
    assert _flag(argv, "--concurrency") == "1"
    assert "--redis-url" not in argv, "the Redis URL carries the password: env HIMO_REDIS_URL, not argv"
    assert "HIMO_REDIS_URL" in {e["name"] for e in c["env"]}
    for probe in ("readinessProbe", "startupProbe", "livenessProbe"):
        code, _ = _ready_probe_code(c, probe)
        assert "HIMO_WORKER_READY_FILE" in code and "getmtime" in code
    assert float(_ready_probe_code(c, "readinessProbe")[1]) == 30
    assert float(_ready_probe_code(c, "livenessProbe")[1]) > 30
    cm = _configmap()
    limit = int(cm["HIMO_TASK_TIME_LIMIT_S"])
    assert w["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] > limit, \
        "warm shutdown must be allowed to outlast the longest task"
    assert int(cm["HIMO_VISIBILITY_TIMEOUT_S"]) >= limit + VISIBILITY_MARGIN_S, \
        "tasks would be redelivered while still running"
    if name == "himo-worker":
        assert queues == ["himo.cpu", "himo.flow", "himo.autolabel"]
        assert "replicas" not in w["spec"], "the HPA owns the replica count"
    else:
        assert queues == ["himo.flow"]
        res = c["resources"]
        assert str(res["limits"]["nvidia.com/gpu"]) == "1"
        assert str(res["requests"].get("nvidia.com/gpu", res["limits"]["nvidia.com/gpu"])) == "1"


def test_worker_hpa_and_keda_target_existing_distinct_deployments():
    hpa = _find("HorizontalPodAutoscaler", "himo-worker")
    ref = hpa["spec"]["scaleTargetRef"]
    assert ref["kind"] == "Deployment" and ref["apiVersion"] == "apps/v1"
    target = _find("Deployment", ref["name"])
    assert "--queues" in _argv(_container(target)) and ref["name"] == "himo-worker"
    assert 1 <= hpa["spec"]["minReplicas"] <= hpa["spec"]["maxReplicas"]
    (metric,) = hpa["spec"]["metrics"]
    assert metric["resource"]["name"] == "cpu" and metric["resource"]["target"]["type"] == "Utilization"
    assert all("cpu" in c["resources"]["requests"] for c in _containers(target)), "Utilization needs CPU requests"

    keda = _find("ScaledObject", "himo-worker-gpu")
    keda_target = keda["spec"]["scaleTargetRef"]["name"]
    assert keda_target != ref["name"], "an HPA and a ScaledObject must not scale the same Deployment"
    gpu = _find("Deployment", keda_target)
    (trigger,) = keda["spec"]["triggers"]
    assert trigger["type"] == "redis"
    assert trigger["metadata"]["listName"] in _flag(_argv(_container(gpu)), "--queues").split(",")
    assert trigger["metadata"]["listName"] == "himo.flow"


def test_env_references_resolve():
    cm_names = {d["metadata"]["name"] for _, d in ALL_DOCS if d["kind"] == "ConfigMap"}
    secrets = {d["metadata"]["name"]: d for _, d in ALL_DOCS if d["kind"] == "Secret"}
    for w in _workloads():
        for c in _containers(w):
            for src in c.get("envFrom", []):
                if "configMapRef" in src:
                    assert src["configMapRef"]["name"] in cm_names
            for e in c.get("env", []):
                ref = e.get("valueFrom", {}).get("secretKeyRef")
                if ref:
                    assert ref["key"] in secrets[ref["name"]]["stringData"]
                res = e.get("valueFrom", {}).get("resourceFieldRef")
                if res:
                    assert res["containerName"] == c["name"]
                    assert res["resource"].split(".", 1)[1] in c["resources"]["limits"]
            defined: set[str] = set()
            for e in c.get("env", []):  # $(VAR) expands only variables defined before it
                for ref in _K8S_VAR.findall(e.get("value", "")):
                    assert ref in defined, \
                        f"{w['metadata']['name']}/{c['name']}: {e['name']} uses $({ref}) before it is defined"
                defined.add(e["name"])
            for ref in _K8S_VAR.findall(" ".join(_argv(c))):
                assert ref in defined, f"{w['metadata']['name']}/{c['name']}: args use undefined $({ref})"
        mounts = {m["name"] for c in _containers(w) for m in c.get("volumeMounts", [])}
        for vol in w["spec"]["template"]["spec"].get("volumes", []):
            assert vol["name"] in mounts, f"{w['metadata']['name']}: volume {vol['name']} is never mounted"
            if "secret" in vol:
                assert vol["secret"]["secretName"] in secrets, f"no example Secret {vol['secret']['secretName']}"
                assert not vol["secret"].get("optional"), "a missing Secret must stop the pod, not degrade it"
                assert vol["secret"].get("defaultMode", 0o644) & 0o007 == 0, "secret files world-readable"
    for d in _find("ConfigMap", "himo-config")["data"].values():
        assert isinstance(d, str), "ConfigMap values must be strings"


_REDIS_UNITS = {"": 1, "b": 1, "k": 1e3, "kb": 2**10, "m": 1e6, "mb": 2**20, "g": 1e9, "gb": 2**30}
_DOCKER_UNITS = {"": 1, "b": 1, "k": 2**10, "m": 2**20, "g": 2**30}


def _bytes(value: str, units: dict) -> float:
    m = re.fullmatch(r"([0-9.]+)([a-z]*)", str(value).lower())
    assert m and m.group(2) in units, f"bad size {value!r}"
    return float(m.group(1)) * units[m.group(2)]


def test_redis_is_persistent_and_noeviction():
    sts = _find("StatefulSet", "redis")
    c = _container(sts, "redis")
    args = c["args"]
    assert args[0] == "redis-server"
    assert _flag(args, "--appendonly") == "yes" and _flag(args, "--appendfsync") == "always"
    assert _flag(args, "--maxmemory-policy") == "noeviction"
    maxmem = _bytes(_flag(args, "--maxmemory"), _REDIS_UNITS)
    assert maxmem > 0, "maxmemory 0 = unlimited: Redis would grow until the OOM killer takes it"
    assert maxmem < 0.75 * _quantity(c["resources"]["limits"]["memory"], _MEM), "no headroom for AOF rewrite fork"
    (claim,) = sts["spec"]["volumeClaimTemplates"]
    mount = next(m for m in c["volumeMounts"] if m["name"] == claim["metadata"]["name"])
    assert mount["mountPath"] == _flag(args, "--dir")
    assert "redis-cli ping" in " ".join(c["readinessProbe"]["exec"]["command"])
    assert sts["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] >= 30
    redis_svc = _find("Service", "redis")
    assert [p["port"] for p in redis_svc["spec"]["ports"]] == [REDIS_PORT]
    assert redis_svc["spec"].get("type", "ClusterIP") == "ClusterIP", "Redis must not leave the cluster"
    for name in REDIS_CLIENTS:
        env = _k8s_env(_container(_find("Deployment", name)), {REDIS_SECRET: "pw"})
        url = urlsplit(env["HIMO_REDIS_URL"])
        assert (url.scheme, url.hostname, url.port) == ("redis", redis_svc["metadata"]["name"], REDIS_PORT), name


def test_deployed_redis_durability_matches_the_recovery_tests():
    """services/README.md promises recovery "as deploy/ does": the tests prove it with devcluster's
    Redis options, so compose and Kubernetes run the same persistence and eviction settings."""
    tested = _devcluster_redis_argv()
    deployed = {"compose": _compose()["services"]["redis"]["command"],
                "k8s": _container(_find("StatefulSet", "redis"), "redis")["args"]}
    for opt in ("--appendonly", "--appendfsync", "--maxmemory-policy", "--auto-aof-rewrite-min-size"):
        for where, argv in deployed.items():
            assert _flag(argv, opt) == _flag(tested, opt), f"{where}: {opt} differs from services/devcluster.py"
    assert _flag(tested, "--appendfsync") == "always", "the recovery tests no longer fsync every write: revisit"
    for where, argv in deployed.items():
        assert argv.count("--appendfsync") == 1 and argv.count("--maxmemory-policy") == 1, where
        assert _bytes(_flag(argv, "--maxmemory"), _REDIS_UNITS) > 0, f"{where}: maxmemory unset"
    for doc in ("deploy/README.md", "services/README.md"):
        assert "appendfsync always" in (ROOT / doc).read_text(), f"{doc} should state appendfsync always"


def test_k8s_redis_password_comes_from_one_secret_and_matches_every_url():
    secrets = _example_secrets()
    pw = "test-password-0123abcd"
    values = {REDIS_SECRET: pw}
    redis = _container(_find("StatefulSet", "redis"), "redis")
    sources = _secret_sources(redis)
    (var,) = [k for k, v in sources.items() if v == REDIS_SECRET]
    assert _flag(_argv(redis), "--requirepass") == f"$({var})", "requirepass from the Secret, nothing literal"
    env = _k8s_env(redis, values)
    assert _flag(_k8s_args(redis, env), "--requirepass") == pw
    assert env["REDISCLI_AUTH"] == pw, "the redis-cli probe must authenticate"
    name, key = REDIS_SECRET
    assert "REPLACE-ME" in secrets[name]["stringData"][key], "the example Secret must hold an obvious placeholder"
    for wname in REDIS_CLIENTS:
        c = _container(_find("Deployment", wname))
        assert REDIS_SECRET in _secret_sources(c).values(), f"{wname}: not from the Secret {name}"
        raw = next(e for e in c["env"] if e["name"] == "HIMO_REDIS_URL")
        assert "value" in raw and _K8S_VAR.search(raw["value"]), \
            f"{wname}: HIMO_REDIS_URL must be built from the Secret"
        url = urlsplit(_k8s_env(c, values)["HIMO_REDIS_URL"])
        assert url.password == pw, f"{wname}: HIMO_REDIS_URL does not carry Redis' password"
        assert "--redis-url" not in _argv(c)
    keda_auth = _find("TriggerAuthentication", "himo-redis")
    assert [(t["parameter"], t["name"], t["key"]) for t in keda_auth["spec"]["secretTargetRef"]] == \
        [("password", *REDIS_SECRET)]
    (trigger,) = _find("ScaledObject", "himo-worker-gpu")["spec"]["triggers"]
    assert trigger["authenticationRef"]["name"] == keda_auth["metadata"]["name"]


def test_no_secret_in_configmap_compose_env_or_images():
    for where, settings in (("configmap.yaml", _configmap()), ("compose.env", _env_file(COMPOSE_ENV))):
        for k, v in settings.items():
            assert not SECRET_NAME.search(k), f"{where}: {k} is a secret: use a Secret / required variable"
            assert "@" not in urlsplit(v).netloc, f"{where}: {k} carries credentials"
        assert "HIMO_REDIS_URL" not in settings, f"{where}: the Redis URL carries the password"
    for w in _workloads():
        for c in _containers(w):
            secret_vars = set(_secret_sources(c))
            for e in c.get("env", []):
                if "value" not in e:
                    continue
                refs = set(_K8S_VAR.findall(e["value"]))
                if SECRET_NAME.search(e["name"]):
                    assert re.fullmatch(r"\$\(\w+\)", e["value"]) and refs <= secret_vars, \
                        f"{w['metadata']['name']}: {e['name']} must come from a Secret"
                netloc = urlsplit(e["value"]).netloc
                if "@" in netloc:
                    userinfo = netloc.rsplit("@", 1)[0]
                    assert re.fullmatch(r"[\w-]*:\$\((\w+)\)", userinfo) and refs <= secret_vars, \
                        f"{w['metadata']['name']}: {e['name']} has a literal credential"
            for a in _argv(c):
                assert not re.search(r"://[^/@]*:[^/@$]+@", a), f"{w['metadata']['name']}: credential in argv"
    # compose: the password only ever as a required variable, never a literal or a default
    for text in _strings(_compose()):
        for m in re.finditer(r"\$\{?" + REDIS_PW + r"([^}]*)\}?", text):
            assert m.group(0).startswith("${") and m.group(1).startswith(":?"), \
                f"{m.group(0)}: use ${{{REDIS_PW}:?...}} so that it cannot be empty"
        assert not re.search(r"redis://[^/@$]*:[^/@$]+@", text), \
            f"literal Redis password in docker-compose.yml: {text}"
    for name in ("Dockerfile.api", "Dockerfile.worker"):
        for word, rest in _dockerfile(name):
            if word in ("ENV", "ARG"):
                assert not SECRET_NAME.search(rest) and "REDIS_URL" not in rest, f"{name}: secret baked in: {rest}"


def test_grpc_tls_from_a_secret_volume_and_ops_settings():
    api = _find("Deployment", "himo-grpc")
    c = _container(api, "grpc")
    cm = _configmap()
    vols = {v["name"]: v for v in api["spec"]["template"]["spec"]["volumes"]}
    secret_mounts = {m["mountPath"]: vols[m["name"]]["secret"]["secretName"]
                     for m in c["volumeMounts"] if "secret" in vols[m["name"]]}
    for key in ("HIMO_GRPC_TLS_CERT", "HIMO_GRPC_TLS_KEY"):
        path = Path(cm[key])
        assert str(path.parent) in secret_mounts, f"{key}={path} is not in a Secret volume of the gRPC pods"
        secret = _example_secrets()[secret_mounts[str(path.parent)]]
        assert path.name in secret["stringData"], f"{key}: {path.name} is not a key of {secret['metadata']['name']}"
    assert next(m for m in c["volumeMounts"] if m["mountPath"] in secret_mounts).get("readOnly") is True
    assert "HIMO_GRPC_TLS_CLIENT_CA" in (K8S / "configmap.yaml").read_text(), "document the mutual-TLS switch"
    compose_env = _env_file(COMPOSE_ENV)
    for where, settings in (("configmap.yaml", cm), ("compose.env", compose_env)):
        assert settings["HIMO_GRPC_REFLECTION"] == "0", where
        assert settings["HIMO_PROTECT_OPS"] == "1", f"{where}: /metrics and /docs need an API key"
        assert float(settings["HIMO_HEADER_TIMEOUT_S"]) == 15, where
    # every HIMO_* variable the deploy files set is one that services/config.py knows
    known = set(re.findall(r"\bHIMO_[A-Z0-9_]+", (ROOT / "services" / "config.py").read_text())) | {REDIS_PW}
    used = set(cm) | set(compose_env)
    used |= {e["name"] for w in _workloads() for c in _containers(w) for e in c.get("env", [])}
    used |= {k for n, s in _compose()["services"].items() for k in (s.get("environment") or {})}
    unknown = sorted(u for u in used if u.startswith("HIMO_") and u not in known)
    assert not unknown, f"settings services/config.py does not know: {unknown}"
    readme = (DEPLOY / "README.md").read_text()
    for var in ("HIMO_GRPC_TLS_CERT", "HIMO_GRPC_TLS_KEY", "HIMO_GRPC_TLS_CLIENT_CA", "HIMO_GRPC_REFLECTION",
                "HIMO_HEADER_TIMEOUT_S", "HIMO_PROTECT_OPS", REDIS_PW):
        assert var in readme, f"deploy/README.md does not document {var}"


def _settings_views() -> list[tuple[str, dict]]:
    """Every place that sets HIMO_* values, and what each container ends up with."""
    views = [("compose.env", _env_file(COMPOSE_ENV)), ("configmap.yaml", _configmap())]
    for name, svc in _compose()["services"].items():
        views.append((f"compose {name}: environment", {k: v for k, v in (svc.get("environment") or {}).items()}))
        views.append((f"compose {name}: container", _compose_service_env(svc)))
    for w in _workloads():
        for c in _containers(w):
            views.append((f"{w['metadata']['name']}/{c['name']}: env",
                          {e["name"]: e["value"] for e in c.get("env", []) if "value" in e}))
            views.append((f"{w['metadata']['name']}/{c['name']}: container",
                          _k8s_env(c, {})))
    return views


def test_visibility_timeout_exceeds_time_limit_wherever_both_are_set():
    both = 0
    for where, env in _settings_views():
        if env.get("HIMO_VISIBILITY_TIMEOUT_S") and env.get("HIMO_TASK_TIME_LIMIT_S"):
            both += 1
            vis, limit = int(env["HIMO_VISIBILITY_TIMEOUT_S"]), int(env["HIMO_TASK_TIME_LIMIT_S"])
            assert vis >= limit + VISIBILITY_MARGIN_S, \
                f"{where}: visibility timeout {vis} s <= time limit {limit} s + {VISIBILITY_MARGIN_S} s"
        elif env.get("HIMO_VISIBILITY_TIMEOUT_S") or env.get("HIMO_TASK_TIME_LIMIT_S"):
            assert "container" not in where, f"{where}: sets only one of visibility timeout / time limit"
    assert both >= 2 + 3 + 3, "the settings never reached the containers"
    for where, env in (("compose.env", _env_file(COMPOSE_ENV)), ("configmap.yaml", _configmap())):
        assert (int(env["HIMO_TASK_TIME_LIMIT_S"]), int(env["HIMO_VISIBILITY_TIMEOUT_S"]),
                int(env["HIMO_RESTORE_INTERVAL_S"])) == \
            (DEPLOYED_TIME_LIMIT_S, DEPLOYED_VISIBILITY_S, DEPLOYED_RESTORE_S), where
    bound = DEPLOYED_VISIBILITY_S + DEPLOYED_RESTORE_S
    assert f"{bound} s" in (DEPLOY / "README.md").read_text(), f"deploy/README.md should state the {bound} s bound"


def test_network_policies_isolate_redis_api_and_workers():
    policies = [d for d in _kustomized_docs() if d["kind"] == "NetworkPolicy"]
    redis = _find("StatefulSet", "redis")
    assert _ingress_sources(policies, redis, REDIS_PORT) == REDIS_CLIENTS, "who may reach Redis on 6379"
    assert _ingress_sources(policies, redis, 26379) == set(), "Redis: nothing but 6379"
    api = _find("Deployment", "himo-api")
    assert _ingress_sources(policies, api, API_PORT) == {ANYONE}, "clients must reach the API"
    for port in (GRPC_PORT, REDIS_PORT, OPS_PORT):
        assert _ingress_sources(policies, api, port) == set(), f"the API accepts only its HTTP port, not {port}"
    grpc_pods = _find("Deployment", "himo-grpc")
    for port in (GRPC_PORT, OPS_PORT):
        assert _ingress_sources(policies, grpc_pods, port) == {ANYONE}, f"the gRPC pods must be reachable on {port}"
    for port in (API_PORT, REDIS_PORT):
        assert _ingress_sources(policies, grpc_pods, port) == set(), f"the gRPC pods accept nothing on {port}"
    for name in ("himo-worker", "himo-worker-gpu"):
        w = _find("Deployment", name)
        assert _ingress_sources(policies, w, API_PORT) == set(), f"{name} needs no ingress"
    for w in _workloads():
        assert _ingress_sources(policies, w, 1) != {ANYONE}, f"{w['metadata']['name']} is not isolated"
    # KEDA's own policy (keda-scaledobject.yaml) lets only the KEDA operator in, only on 6379
    (keda_pol,) = [d for n, d in ALL_DOCS if n == "keda-scaledobject.yaml" and d["kind"] == "NetworkPolicy"]
    assert _label_selects(keda_pol["spec"]["podSelector"], redis["spec"]["template"]["metadata"]["labels"])
    (rule,) = keda_pol["spec"]["ingress"]
    assert [p["port"] for p in rule["ports"]] == [REDIS_PORT]
    (peer,) = rule["from"]
    assert peer["namespaceSelector"]["matchLabels"] and peer["podSelector"]["matchLabels"], "KEDA operator pods only"


def test_network_policy_check_is_not_vacuous():
    policies = [d for d in _kustomized_docs() if d["kind"] == "NetworkPolicy"]
    redis = _find("StatefulSet", "redis")
    redis_pol = next(p for p in policies if p["metadata"]["name"] == "himo-redis")
    others = [p for p in policies if p is not redis_pol]
    open_from = copy.deepcopy(redis_pol)
    del open_from["spec"]["ingress"][0]["from"]
    any_ns = copy.deepcopy(redis_pol)
    any_ns["spec"]["ingress"][0]["from"].append({"namespaceSelector": {}})
    wide = copy.deepcopy(redis_pol)
    wide["spec"]["ingress"][0]["from"] = [{"podSelector": {}}]
    assert _ingress_sources(others, redis, REDIS_PORT) == {ANYONE}, "no policy: Redis open"
    assert _ingress_sources(others + [open_from], redis, REDIS_PORT) == {ANYONE}
    assert ANYONE in _ingress_sources(others + [any_ns], redis, REDIS_PORT)
    assert _ingress_sources(others + [wide], redis, REDIS_PORT) == {w["metadata"]["name"] for w in _workloads()}


# --------------------------------------------------------------------------- docker-compose.yml

def _compose_validator():
    raw = COMPOSE_SCHEMA.read_bytes()
    assert hashlib.sha256(raw).hexdigest() == COMPOSE_SCHEMA_SHA256, \
        "deploy/compose-spec/compose_spec.json differs from the vendored upstream file"
    schema = json.loads(raw)
    return jsonschema.Draft201909Validator(schema)


def test_compose_matches_compose_spec_schema():
    errors = sorted(_compose_validator().iter_errors(_compose()), key=lambda e: list(e.path))
    assert not errors, "\n".join(f"{'.'.join(map(str, e.path))}: {e.message}" for e in errors)


def test_compose_schema_validation_is_not_vacuous():
    v = _compose_validator()
    typo = _compose()
    typo["services"]["api"]["healthcheck"]["intervall"] = "5s"
    bad_condition = _compose()
    bad_condition["services"]["worker"]["depends_on"]["redis"]["condition"] = "service_ready"
    bad_type = _compose()
    bad_type["services"]["worker"]["deploy"]["replicas"] = "two"
    for bad in (typo, bad_condition, bad_type):
        assert list(v.iter_errors(bad)), "the schema accepted a broken compose file"


def test_compose_structure():
    c = _compose()
    svcs = c["services"]
    assert {"redis", "api", "worker"} <= set(svcs)
    for name, svc in svcs.items():
        assert svc["healthcheck"]["test"], f"{name} has no health check"
        assert "container_name" not in svc, f"{name}: container_name prevents scaling"
    for name in ("api", "worker", "worker-gpu"):
        assert svcs[name]["depends_on"] == {"redis": {"condition": "service_healthy"}}, name
        assert "./data:/data:ro" in svcs[name]["volumes"], name
        assert svcs[name]["env_file"] == "deploy/compose.env", name
        assert (ROOT / svcs[name]["env_file"]).is_file()
        assert svcs[name]["command"][0] == "himo"
        assert "--redis-url" not in svcs[name]["command"], "the Redis URL carries the password: env, not argv"
        assert "HIMO_REDIS_URL" in svcs[name]["environment"], name

    redis = svcs["redis"]
    assert redis["image"].startswith("redis:7")
    cmd = redis["command"]
    assert _flag(cmd, "--appendonly") == "yes" and _flag(cmd, "--appendfsync") == "always"
    assert _flag(cmd, "--maxmemory-policy") == "noeviction"
    maxmem = _bytes(_flag(cmd, "--maxmemory"), _REDIS_UNITS)
    assert 0 < maxmem < 0.75 * _bytes(redis["deploy"]["resources"]["limits"]["memory"], _DOCKER_UNITS), \
        "maxmemory unset, or no headroom for the AOF rewrite fork"
    assert not {"ports", "network_mode"} & set(redis), "Redis must not be reachable from the host"
    vol = next(v for v in redis["volumes"] if v.endswith(":/data"))
    assert vol.split(":")[0] in c["volumes"], "redis data must be a named volume"
    assert "redis-cli ping" in " ".join(redis["healthcheck"]["test"])

    api = svcs["api"]
    assert api["command"][:2] == ["himo", "serve"]
    assert int(_flag(api["command"], "--port")) == API_PORT
    assert int(_flag(api["command"], "--grpc-port")) == GRPC_PORT
    published = {p.rsplit(":", 2)[-1] for p in api["ports"]}
    assert published == {str(API_PORT), str(GRPC_PORT)}
    assert all(p.rsplit(":", 2)[-2] == p.rsplit(":", 1)[-1] for p in api["ports"])
    assert "/healthz" in " ".join(api["healthcheck"]["test"])
    assert "HIMO_API_KEYS" in api["environment"] and api["environment"]["HIMO_API_KEYS"] is None, \
        "API keys come from the caller's shell, never from this file"

    worker = svcs["worker"]
    assert worker["command"][:2] == ["himo", "worker"]
    assert _flag(worker["command"], "--queues") == "himo.cpu,himo.flow,himo.autolabel"
    assert _flag(worker["command"], "--concurrency") == "1"
    assert worker["deploy"]["replicas"] == 2
    limit = int(_env_file(COMPOSE_ENV)["HIMO_TASK_TIME_LIMIT_S"])
    assert _duration_s(worker["stop_grace_period"]) > limit
    assert "HIMO_WORKER_READY_FILE" in " ".join(worker["healthcheck"]["test"])

    gpu = svcs["worker-gpu"]
    assert gpu["profiles"] == ["gpu"], "the GPU worker must be opt-in"
    assert _flag(gpu["command"], "--queues") == "himo.flow"
    (dev,) = gpu["deploy"]["resources"]["reservations"]["devices"]
    assert dev["capabilities"] == ["gpu"]
    assert _duration_s(gpu["stop_grace_period"]) > limit


def test_compose_env_agrees_with_configmap():
    compose_env = _env_file(COMPOSE_ENV)
    for key, value in COMPOSE_ONLY_SETTINGS.items():
        assert compose_env.pop(key) == value
    cm = dict(_configmap())
    for key in K8S_ONLY_SETTINGS:
        cm.pop(key)
    assert compose_env == cm
    assert int(compose_env["HIMO_VISIBILITY_TIMEOUT_S"]) > int(compose_env["HIMO_TASK_TIME_LIMIT_S"])


def test_compose_redis_password_is_required_and_consistent():
    c = _compose()
    base = {k: v for k, v in os.environ.items() if k != REDIS_PW}
    for env in (base, {**base, REDIS_PW: ""}):
        with pytest.raises(_Unset):  # compose refuses to start: no silently empty password
            _render(c, env)
    pw = "0123456789abcdef-test"
    svcs = _render(c, {**base, REDIS_PW: pw})["services"]
    redis = svcs["redis"]
    assert _flag(redis["command"], "--requirepass") == pw
    assert redis["environment"]["REDISCLI_AUTH"] == pw, "the health check's redis-cli must authenticate"
    for name in COMPOSE_REDIS_CLIENTS:
        url = urlsplit(_compose_service_env(svcs[name])["HIMO_REDIS_URL"])
        assert (url.scheme, url.hostname, url.port, url.path) == ("redis", "redis", REDIS_PORT, "/0"), name
        assert url.password == pw, f"{name}: HIMO_REDIS_URL does not carry Redis' password"
    assert "HIMO_REDIS_URL" not in _env_file(COMPOSE_ENV), "compose.env is committed: no password there"


def test_docker_compose_config():
    env = {**os.environ, "HIMO_API_KEYS": "test-key", REDIS_PW: "test-password"}
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        argv = [docker, "compose", "-f", str(COMPOSE_FILE), "config", "-q"]
    elif shutil.which("docker-compose"):
        argv = [shutil.which("docker-compose"), "-f", str(COMPOSE_FILE), "config", "-q"]
    else:
        pytest.skip("neither the docker compose plugin nor docker-compose is installed")
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr
    del env[REDIS_PW]
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert out.returncode != 0 and REDIS_PW in out.stderr, "compose must refuse to run without the Redis password"


# --------------------------------------------------------------------------- Dockerfiles

@pytest.mark.parametrize("name,extras", [("Dockerfile.api", ["service"]),
                                         ("Dockerfile.worker", ["service"])])
def test_dockerfile(name, extras):
    df = _dockerfile(name)
    args = dict(a.split("=", 1) for a in _instr(df, "ARG") if "=" in a)
    (base,) = _instr(df, "FROM")
    base = re.sub(r"\$\{(\w+)\}", lambda m: args[m.group(1)], base)
    assert base == "python:3.11-slim"

    runs = [i for i, (w, _) in enumerate(df) if w == "RUN"]
    users = [(i, rest) for i, (w, rest) in enumerate(df) if w == "USER"]
    assert users, "no USER: the container would run as root"
    last_user_idx, user = users[-1]
    uid = user.split(":")[0]
    assert uid.isdigit() and int(uid) == HIMO_UID, "numeric non-root USER (for runAsNonRoot)"
    assert last_user_idx > max(runs), "USER must come after the last RUN"

    spec = f".[{','.join(extras)}]"
    if "HIMO_EXTRAS" in args:  # the extras are a build argument; its default is the image's
        assert args["HIMO_EXTRAS"] == ",".join(extras)
        pip = [r for r in _instr(df, "RUN") if '".[${HIMO_EXTRAS}]"' in r]
    else:
        pip = [r for r in _instr(df, "RUN") if f"'{spec}'" in r]
    assert pip and "pip install --no-cache-dir" in pip[0], f"no pip install --no-cache-dir '{spec}'"
    optional = _pyproject()["project"]["optional-dependencies"]
    assert set(extras) <= set(optional), "the Dockerfile names an extra pyproject.toml lacks"
    # the default images carry no torch: ONNX Runtime (in 'service') serves the SeFlow++ model
    assert "torch" not in extras and any(d.startswith("himo[infer]") for d in optional["service"])
    assert any(d.startswith("onnxruntime") for d in optional["infer"])

    cmd = json.loads(_instr(df, "CMD")[-1])
    assert cmd[0] == "himo"
    hc = _healthcheck_cmd(df)
    assert hc[:2] == ["python", "-c"]
    if name == "Dockerfile.api":
        assert cmd[:2] == ["himo", "serve"] and _flag(cmd, "--host") == "0.0.0.0"
        assert int(_flag(cmd, "--port")) == API_PORT and int(_flag(cmd, "--grpc-port")) == GRPC_PORT
        (expose,) = _instr(df, "EXPOSE")
        assert set(expose.split()) == {str(API_PORT), str(GRPC_PORT)}
        assert f"http://127.0.0.1:{API_PORT}/healthz" in hc[2]
    else:
        assert cmd == ["himo", "worker", "--queues", "himo.cpu,himo.flow,himo.autolabel", "--concurrency", "1"]
        assert "HIMO_WORKER_READY_FILE" in hc[2]
        torch_pin = next(d for d in optional["torch"] if d.startswith("torch"))
        pinned = re.search(r"torch==([0-9.]+)", " ".join(_instr(df, "RUN")))
        assert pinned and f"torch=={pinned.group(1)}" == torch_pin, \
            f"the CPU torch install ({pinned and pinned.group(0)}) drifted from pyproject ({torch_pin})"
        assert "TORCH_INDEX_URL" in args, "the GPU variant is selected with --build-arg TORCH_INDEX_URL="
        assert "*,torch,*)" in " ".join(_instr(df, "RUN")), "torch is installed only when HIMO_EXTRAS names it"


def test_dockerignore_keeps_what_the_build_needs():
    patterns = [ln.strip() for ln in (ROOT / ".dockerignore").read_text().splitlines()
                if ln.strip() and not ln.startswith("#")]
    for must in (".venv", ".git", "out", "tests"):
        assert must in patterns, f".dockerignore should exclude {must}"
    needed = ["pyproject.toml", "README.md", "himo_lib", "services"]
    for path in needed:
        assert not any(Path(path).match(p) or path == p for p in patterns), f"{path} is needed by pip install ."


# --------------------------------------------------------------------------- probe commands, for real

def _all_ready_probe_codes() -> dict[str, tuple[str, str]]:
    out = {}
    for name in ("himo-worker", "himo-worker-gpu"):
        c = _container(_find("Deployment", name), "worker")
        for probe in ("readinessProbe", "startupProbe", "livenessProbe"):
            out[f"{name}.{probe}"] = _ready_probe_code(c, probe)
    for svc in ("worker", "worker-gpu"):
        test = _compose()["services"][svc]["healthcheck"]["test"]
        assert test[:3] == ["CMD", "python", "-c"]
        out[f"compose.{svc}"] = (test[3], test[4])
    hc = _healthcheck_cmd(_dockerfile("Dockerfile.worker"))
    out["Dockerfile.worker"] = (hc[2], hc[3])
    return out


def test_worker_ready_probe_behaves(tmp_path):
    codes = _all_ready_probe_codes()
    assert len({code for code, _ in codes.values()}) == 1, "the ready-file check differs between files"
    code = next(iter(codes.values()))[0]
    ready = tmp_path / "ready"

    def probe(max_age: str) -> int:
        env = {**os.environ, "HIMO_WORKER_READY_FILE": str(ready)}
        return subprocess.run([sys.executable, "-c", code, max_age], env=env, timeout=30).returncode

    assert probe("30") == 1, "no ready file: not ready"
    ready.touch()
    assert probe("30") == 0, "fresh ready file: ready"
    stale = time.time() - 60
    os.utime(ready, (stale, stale))
    assert probe("30") == 1, "file 60 s old: not ready"
    assert probe("300") == 0, "file 60 s old: still alive for the liveness threshold"


class _Health(http.server.BaseHTTPRequestHandler):
    status = 200

    def do_GET(self):  # noqa: N802
        code = self.status if self.path == "/healthz" else 404
        self.send_response(code)
        self.end_headers()
        self.wfile.write(b"ok")

    def log_message(self, *args):
        pass


def test_api_healthcheck_command_behaves():
    codes = {
        "Dockerfile.api": _healthcheck_cmd(_dockerfile("Dockerfile.api"))[2],
        "compose.api": _compose()["services"]["api"]["healthcheck"]["test"][3],
    }
    assert len(set(codes.values())) == 1, "the API health check differs between files"
    port = _free_port()
    code = codes["Dockerfile.api"].replace(f":{API_PORT}/", f":{port}/")
    assert code != codes["Dockerfile.api"]

    def run() -> int:
        return subprocess.run([sys.executable, "-c", code], capture_output=True, timeout=30).returncode

    assert run() != 0, "nothing listening: unhealthy"
    server = http.server.ThreadingHTTPServer(("127.0.0.1", port), _Health)
    thread = threading.Thread(target=server.serve_forever, daemon=True)
    thread.start()
    try:
        _Health.status = 200
        assert run() == 0
        _Health.status = 503
        assert run() != 0
    finally:
        _Health.status = 200
        server.shutdown()
        server.server_close()


def _redis_cli(port: int, *args: str, password: str | None = None) -> str:
    env = {k: v for k, v in os.environ.items() if k != "REDISCLI_AUTH"}
    if password is not None:
        env["REDISCLI_AUTH"] = password
    out = subprocess.run(["redis-cli", "-p", str(port), *args], capture_output=True, text=True, timeout=10, env=env)
    return (out.stdout + out.stderr).strip()


@pytest.mark.parametrize("where", ["compose", "k8s"])
def test_redis_command_line_persists_across_restart(where, tmp_path):
    if not (shutil.which("redis-server") and shutil.which("redis-cli")):
        pytest.skip("redis-server / redis-cli not installed")
    pw = os.urandom(16).hex()
    if where == "compose":
        svcs = _render(_compose(), {**os.environ, REDIS_PW: pw})["services"]
        argv = list(svcs["redis"]["command"])
        container_env = {k: str(v) for k, v in svcs["redis"]["environment"].items()}
        health = svcs["redis"]["healthcheck"]["test"][1]
        client_url = _compose_service_env(svcs["api"])["HIMO_REDIS_URL"]
    else:
        c = _container(_find("StatefulSet", "redis"), "redis")
        container_env = _k8s_env(c, {REDIS_SECRET: pw})
        argv = _k8s_args(c, container_env)
        health = c["readinessProbe"]["exec"]["command"][2]
        client_url = _k8s_env(_container(_find("Deployment", "himo-api")), {REDIS_SECRET: pw})["HIMO_REDIS_URL"]
    port = _free_port()
    if "--dir" in argv:  # Redis chdirs while parsing --dir, so /data must go, not be overridden
        i = argv.index("--dir")
        assert argv[i + 1] == "/data"
        del argv[i:i + 2]
    # later directives win: keep it on loopback, on a free port, in a temporary directory
    argv = [shutil.which("redis-server"), *argv[1:], "--port", str(port), "--bind", "127.0.0.1",
            "--dir", str(tmp_path), "--save", "", "--daemonize", "no"]
    health = health.replace("redis-cli ", f"redis-cli -p {port} ")

    def start() -> subprocess.Popen:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        for _ in range(100):
            if _redis_cli(port, "ping", password=pw) == "PONG":
                return proc
            time.sleep(0.05)
        proc.kill()
        pytest.fail("redis-server did not answer PONG")

    def cfg(name: str) -> list[str]:
        return _redis_cli(port, "config", "get", name, password=pw).split()

    proc = start()
    try:
        assert "NOAUTH" in _redis_cli(port, "ping"), "Redis answers without the password"
        assert "WRONGPASS" in _redis_cli(port, "ping", password=pw + "x")
        probe_env = {**{k: v for k, v in os.environ.items() if k != "REDISCLI_AUTH"}, **container_env}
        assert subprocess.run(["sh", "-c", health], env=probe_env, timeout=10).returncode == 0, \
            "the health check fails against the password-protected Redis"
        assert cfg("appendonly") == ["appendonly", "yes"]
        assert cfg("appendfsync") == ["appendfsync", "always"]
        assert cfg("maxmemory-policy") == ["maxmemory-policy", "noeviction"]
        assert int(cfg("maxmemory")[1]) == _bytes(_flag(argv, "--maxmemory"), _REDIS_UNITS) > 0
        if sys.platform.startswith("linux") and shutil.which("ps"):
            title = subprocess.run(["ps", "-o", "args=", "-p", str(proc.pid)], capture_output=True, text=True).stdout
            assert title.strip() and pw not in title, "the password shows in the process list"
        redis_py = pytest.importorskip("redis")
        url = urlsplit(client_url)
        local = url._replace(netloc=f"{url.netloc.rsplit('@', 1)[0]}@127.0.0.1:{port}").geturl()
        client = redis_py.Redis.from_url(local, socket_timeout=5)
        assert client.ping(), "the URL the API and workers get does not authenticate"
        client.close()
        assert _redis_cli(port, "rpush", "himo.flow", "job-1", password=pw) == "1"
        _redis_cli(port, "shutdown", password=pw)
        proc.wait(timeout=10)
        proc = start()
        assert _redis_cli(port, "lrange", "himo.flow", "0", "-1", password=pw) == "job-1", \
            "queued job lost on restart"
    finally:
        if proc.poll() is None:
            proc.terminate()
            proc.wait(timeout=10)


# --------------------------------------------------------------------------- the CLI contract

def _cli_flags(command: str) -> set[str] | None:
    try:
        import click
        from services.cli import main  # the `himo` entry point: library commands + serve/worker
    except Exception as e:  # pragma: no cover
        pytest.skip(f"himo CLI not importable: {e}")
    cmd = main.get_command(click.Context(main), command)
    if cmd is None:
        return None
    return {o for p in cmd.params for o in (*p.opts, *p.secondary_opts)}


@pytest.mark.parametrize("command", ["serve", "worker"])
def test_deploy_files_use_only_flags_the_cli_has(command):
    flags = _cli_flags(command)
    if flags is None:
        pytest.fail(f"`himo {command}` is missing from services/cli.py")
    argvs = [json.loads(_instr(_dockerfile(f), "CMD")[-1]) for f in ("Dockerfile.api", "Dockerfile.worker")]
    argvs += [s["command"] for s in _compose()["services"].values() if s.get("command", [None])[0] == "himo"]
    argvs += [_argv(c) for w in _workloads() for c in _containers(w) if _argv(c)[:1] == ["himo"]]
    used = {a for argv in argvs if argv[1] == command for a in argv if a.startswith("--")}
    assert used, f"no deploy file runs `himo {command}`"
    assert used <= flags, f"`himo {command}` does not accept {sorted(used - flags)}"
