"""The Kubernetes manifests in deploy/: every resource validates strictly against the Kubernetes
schemas (kubernetes-validate, offline), the kustomization lists every manifest, and the pieces
agree with each other and with the server (ports, probes, drain time, selectors, settings)."""

from __future__ import annotations

import copy
import re
from pathlib import Path
from typing import Any

import kubernetes_validate
import pytest
import yaml

DEPLOY = Path(__file__).resolve().parents[1]
REPO = DEPLOY.parent
K8S_VERSION = "1.37.0"


def manifests() -> list[Path]:
    return sorted(p for p in DEPLOY.glob("*.yaml") if p.name != "kustomization.yaml")


def resources() -> list[dict[str, Any]]:
    out: list[dict[str, Any]] = []
    for p in manifests():
        out.extend(d for d in yaml.safe_load_all(p.read_text()) if d)
    return out


def one(kind: str, name: str = "a2r-server") -> dict[str, Any]:
    found = [r for r in resources() if r["kind"] == kind and r["metadata"]["name"] == name]
    assert len(found) == 1, f"{kind}/{name}: {len(found)} found"
    return found[0]


@pytest.mark.parametrize("path", manifests(), ids=lambda p: p.name)
def test_every_resource_validates_strictly(path: Path) -> None:
    for doc in yaml.safe_load_all(path.read_text()):
        kubernetes_validate.validate(doc, K8S_VERSION, strict=True)


def test_the_validator_rejects_a_misspelt_field() -> None:
    bad = copy.deepcopy(one("Deployment"))
    bad["spec"]["template"]["spec"]["containers"][0]["readinesProbe"] = {"grpc": {"port": 1}}
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, K8S_VERSION, strict=True)


def test_the_kustomization_lists_every_manifest() -> None:
    k = yaml.safe_load((DEPLOY / "kustomization.yaml").read_text())
    assert sorted(k["resources"]) == sorted(p.name for p in manifests())


def server_env_names() -> set[str]:
    config = (REPO / "server" / "src" / "config.rs").read_text()
    return set(re.findall(r'env = "(A2R_[A-Z0-9_]+)"', config))


def test_the_config_map_sets_only_real_server_settings() -> None:
    data = one("ConfigMap")["data"]
    unknown = set(data) - server_env_names()
    assert not unknown, f"not server settings: {unknown}"


def test_ports_probes_and_drain_agree_with_the_server_settings() -> None:
    data = one("ConfigMap")["data"]
    grpc_port = int(data["A2R_ADDR"].rsplit(":", 1)[1])
    metrics_port = int(data["A2R_METRICS_ADDR"].rsplit(":", 1)[1])
    pod = one("Deployment")["spec"]["template"]
    server = next(c for c in pod["spec"]["containers"] if c["name"] == "server")
    ports = {p["name"]: p["containerPort"] for p in server["ports"]}
    assert ports == {"grpc": grpc_port, "metrics": metrics_port}
    for probe in ("startupProbe", "readinessProbe", "livenessProbe"):
        assert server[probe]["grpc"]["port"] == grpc_port, probe
    assert pod["metadata"]["annotations"]["prometheus.io/port"] == str(metrics_port)
    # The pod is given time for the preStop pause and the whole drain before SIGKILL.
    drain = int(data["A2R_SHUTDOWN_GRACE_SECONDS"])
    pause = server["lifecycle"]["preStop"]["sleep"]["seconds"]
    assert pod["spec"]["terminationGracePeriodSeconds"] > drain + pause
    # The model volume holds what A2R_MODEL_DIR and A2R_BACKBONES name.
    mount = next(m for m in server["volumeMounts"] if m["name"] == "models")["mountPath"]
    assert data["A2R_MODEL_DIR"].startswith(mount + "/")
    assert data["A2R_BACKBONES"].startswith(mount + "/")


def test_selectors_and_targets_match_the_pods() -> None:
    deployment = one("Deployment")
    labels = deployment["spec"]["template"]["metadata"]["labels"]
    assert deployment["spec"]["selector"]["matchLabels"].items() <= labels.items()
    for svc in (one("Service"), one("Service", "a2r-server-headless")):
        assert svc["spec"]["selector"].items() <= labels.items()
    assert one("Service", "a2r-server-headless")["spec"]["clusterIP"] == "None"
    assert one("PodDisruptionBudget")["spec"]["selector"]["matchLabels"].items() <= labels.items()
    target = one("HorizontalPodAutoscaler")["spec"]["scaleTargetRef"]
    assert (target["kind"], target["name"]) == ("Deployment", "a2r-server")
    assert one("PodDisruptionBudget")["spec"]["minAvailable"] < deployment["spec"]["replicas"]
