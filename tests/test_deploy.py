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
- The probe one-liners are run for real (ready file fresh / stale / missing; /healthz 200 / 503 /
  down), and Redis' command line is run with the local redis-server when there is one.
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

import jsonschema
import pytest
import yaml

import kubernetes_validate  # in the `test` extra of pyproject.toml: a missing install is a failure

try:
    import tomllib
except ModuleNotFoundError:  # Python 3.10
    tomllib = pytest.importorskip("tomli")

ROOT = Path(__file__).resolve().parents[1]
DEPLOY = ROOT / "deploy"
K8S = DEPLOY / "k8s"
COMPOSE_FILE = ROOT / "docker-compose.yml"
COMPOSE_ENV = DEPLOY / "compose.env"
COMPOSE_SCHEMA = DEPLOY / "compose-spec" / "compose_spec.json"
COMPOSE_SCHEMA_SHA256 = "0dc04bd346dcfee1b1419628fff79937bbf076925f298f272a2b490e2b112bac"

# Files of deploy/k8s that kustomization.yaml must NOT list, and why.
NOT_IN_KUSTOMIZATION = {
    "secret-example.yaml": "placeholder API keys; the operator creates the Secret",
    "keda-scaledobject.yaml": "needs the KEDA CRDs",
}
# Kinds that have no schema in kubernetes-validate, and why.
NO_K8S_SCHEMA = {
    ("kustomize.config.k8s.io/v1beta1", "Kustomization"): "kustomize's own file, not an API object",
    ("keda.sh/v1alpha1", "ScaledObject"): "KEDA CRD, not part of the Kubernetes OpenAPI schemas",
}
API_PORT, GRPC_PORT = 8000, 50051
HIMO_UID = 10001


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
    expected = {"himo-api": "himo-api", "redis": "redis", "redis-headless": "redis"}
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
    assert api_svc["http"]["port"] == API_PORT and api_svc["grpc"]["port"] == GRPC_PORT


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
    assert int(_flag(argv, "--port")) == API_PORT and int(_flag(argv, "--grpc-port")) == GRPC_PORT
    assert _flag(argv, "--host") == "0.0.0.0"
    assert {p["containerPort"] for p in c["ports"]} == {API_PORT, GRPC_PORT}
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
    assert "$(HIMO_REDIS_URL)" in argv and "HIMO_REDIS_URL" in _configmap()


def test_api_pdb_selects_the_api_and_allows_a_disruption():
    pdb = _find("PodDisruptionBudget", "himo-api")
    api = _find("Deployment", "himo-api")
    assert pdb["spec"]["selector"]["matchLabels"] == api["spec"]["selector"]["matchLabels"]
    assert 1 <= pdb["spec"]["minAvailable"] < api["spec"]["replicas"]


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
    assert "$(HIMO_REDIS_URL)" == _flag(argv, "--redis-url")
    for probe in ("readinessProbe", "startupProbe", "livenessProbe"):
        code, _ = _ready_probe_code(c, probe)
        assert "HIMO_WORKER_READY_FILE" in code and "getmtime" in code
    assert float(_ready_probe_code(c, "readinessProbe")[1]) == 30
    assert float(_ready_probe_code(c, "livenessProbe")[1]) > 30
    cm = _configmap()
    limit = int(cm["HIMO_TASK_TIME_LIMIT_S"])
    assert w["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] > limit, \
        "warm shutdown must be allowed to outlast the longest task"
    assert int(cm["HIMO_VISIBILITY_TIMEOUT_S"]) > limit, "tasks would be redelivered while still running"
    if name == "himo-worker":
        assert queues == ["himo.cpu", "himo.flow"]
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
    for d in _find("ConfigMap", "himo-config")["data"].values():
        assert isinstance(d, str), "ConfigMap values must be strings"


def test_redis_is_persistent_and_noeviction():
    sts = _find("StatefulSet", "redis")
    c = _container(sts, "redis")
    args = c["args"]
    assert args[0] == "redis-server"
    assert _flag(args, "--appendonly") == "yes" and _flag(args, "--appendfsync") == "everysec"
    assert _flag(args, "--maxmemory-policy") == "noeviction"
    maxmem = _quantity(_flag(args, "--maxmemory").replace("gb", "G").replace("mb", "M"), _MEM)
    assert maxmem < 0.75 * _quantity(c["resources"]["limits"]["memory"], _MEM), "no headroom for AOF rewrite fork"
    (claim,) = sts["spec"]["volumeClaimTemplates"]
    mount = next(m for m in c["volumeMounts"] if m["name"] == claim["metadata"]["name"])
    assert mount["mountPath"] == _flag(args, "--dir")
    assert "redis-cli ping" in " ".join(c["readinessProbe"]["exec"]["command"])
    assert sts["spec"]["template"]["spec"]["terminationGracePeriodSeconds"] >= 30
    assert _configmap()["HIMO_REDIS_URL"].startswith(f"redis://{_find('Service', 'redis')['metadata']['name']}:6379/")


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
        assert _flag(svcs[name]["command"], "--redis-url") == _env_file(COMPOSE_ENV)["HIMO_REDIS_URL"]

    redis = svcs["redis"]
    assert redis["image"].startswith("redis:7")
    cmd = redis["command"]
    assert _flag(cmd, "--appendonly") == "yes" and _flag(cmd, "--appendfsync") == "everysec"
    assert _flag(cmd, "--maxmemory-policy") == "noeviction"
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
    assert _flag(worker["command"], "--queues") == "himo.cpu,himo.flow"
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
    assert compose_env.pop("HIMO_DATA_ROOTS") == "/data"
    assert compose_env == _configmap()
    assert int(compose_env["HIMO_VISIBILITY_TIMEOUT_S"]) > int(compose_env["HIMO_TASK_TIME_LIMIT_S"])


def test_docker_compose_config():
    env = {**os.environ, "HIMO_API_KEYS": "test-key"}
    docker = shutil.which("docker")
    if docker and subprocess.run([docker, "compose", "version"], capture_output=True).returncode == 0:
        argv = [docker, "compose", "-f", str(COMPOSE_FILE), "config", "-q"]
    elif shutil.which("docker-compose"):
        argv = [shutil.which("docker-compose"), "-f", str(COMPOSE_FILE), "config", "-q"]
    else:
        pytest.skip("neither the docker compose plugin nor docker-compose is installed")
    out = subprocess.run(argv, capture_output=True, text=True, timeout=120, cwd=ROOT, env=env)
    assert out.returncode == 0, out.stderr


# --------------------------------------------------------------------------- Dockerfiles

@pytest.mark.parametrize("name,extras", [("Dockerfile.api", ["service"]),
                                         ("Dockerfile.worker", ["service", "torch"])])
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
    pip = [r for r in _instr(df, "RUN") if f"'{spec}'" in r]
    assert pip and "pip install --no-cache-dir" in pip[0], f"no pip install --no-cache-dir '{spec}'"
    optional = _pyproject()["project"]["optional-dependencies"]
    assert set(extras) <= set(optional), "the Dockerfile names an extra pyproject.toml lacks"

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
        assert cmd == ["himo", "worker", "--queues", "himo.cpu,himo.flow", "--concurrency", "1"]
        assert "HIMO_WORKER_READY_FILE" in hc[2]
        torch_pin = next(d for d in optional["torch"] if d.startswith("torch"))
        pinned = re.search(r"torch==([0-9.]+)", " ".join(_instr(df, "RUN")))
        assert pinned and f"torch=={pinned.group(1)}" == torch_pin, \
            f"the CPU torch install ({pinned and pinned.group(0)}) drifted from pyproject ({torch_pin})"
        assert "TORCH_INDEX_URL" in args, "the GPU variant is selected with --build-arg TORCH_INDEX_URL="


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


def _redis_cli(port: int, *args: str) -> str:
    out = subprocess.run(["redis-cli", "-p", str(port), *args], capture_output=True, text=True, timeout=10)
    return out.stdout.strip()


@pytest.mark.parametrize("where", ["compose", "k8s"])
def test_redis_command_line_persists_across_restart(where, tmp_path):
    if not (shutil.which("redis-server") and shutil.which("redis-cli")):
        pytest.skip("redis-server / redis-cli not installed")
    if where == "compose":
        argv = list(_compose()["services"]["redis"]["command"])
        health = _compose()["services"]["redis"]["healthcheck"]["test"][1]
    else:
        c = _container(_find("StatefulSet", "redis"), "redis")
        argv = list(c["args"])
        health = c["readinessProbe"]["exec"]["command"][2]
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
            if _redis_cli(port, "ping") == "PONG":
                return proc
            time.sleep(0.05)
        proc.kill()
        pytest.fail("redis-server did not answer PONG")

    proc = start()
    try:
        assert subprocess.run(["sh", "-c", health], timeout=10).returncode == 0
        assert _redis_cli(port, "config", "get", "appendonly").split() == ["appendonly", "yes"]
        assert _redis_cli(port, "config", "get", "appendfsync").split() == ["appendfsync", "everysec"]
        assert _redis_cli(port, "config", "get", "maxmemory-policy").split() == ["maxmemory-policy", "noeviction"]
        assert _redis_cli(port, "rpush", "himo.flow", "job-1") == "1"
        _redis_cli(port, "shutdown")
        proc.wait(timeout=10)
        proc = start()
        assert _redis_cli(port, "lrange", "himo.flow", "0", "-1") == "job-1", "queued job lost on restart"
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
