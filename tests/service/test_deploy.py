"""docker-compose.yml, the Dockerfile, prometheus.yml and the Kubernetes manifests, parsed (Docker does not run on
the development machines) and checked against the code they start."""
from pathlib import Path

import yaml

from services.jobs import STAGES
from services.settings import Settings

ROOT = Path(__file__).resolve().parents[2]


def _setting_names() -> set[str]:
    names = set()
    for name, f in Settings.model_fields.items():
        names.add(f"HOI_{name.upper()}")
        if f.validation_alias is not None:
            names |= set(f.validation_alias.choices)
    return names | {"OMP_NUM_THREADS"}


def _k8s_docs():
    docs = []
    for p in sorted((ROOT / "deploy" / "k8s").glob("*.yaml")):
        docs += [d for d in yaml.safe_load_all(p.read_text()) if d]
    return docs


def test_compose_has_every_component_and_scalable_workers():
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    services = compose["services"]
    assert {"redis", "minio", "minio-init", "gateway", "prometheus", *STAGES} <= set(services)
    for stage in STAGES:
        svc = services[stage]
        cmd = svc["command"]
        assert cmd[:3] == ["celery", "-A", f"services.{stage}.tasks"] and cmd[cmd.index("-Q") + 1] == stage
        # --scale needs replicas that don't fight over a container name or a host port
        assert "container_name" not in svc and "ports" not in svc
        assert svc["environment"]["HOI_METRICS_PORT"] == "9100"
        assert (ROOT / "services" / stage / "tasks.py").is_file()
    assert "mc mb" in " ".join(services["minio-init"]["entrypoint"])  # the bucket is created at start
    assert services["gateway"]["command"][:2] == ["uvicorn", "services.gateway.app:app"]
    for name, svc in services.items():
        if name.startswith("minio") or name in ("redis", "prometheus"):
            continue
        unknown = set(svc["environment"]) - _setting_names()
        assert not unknown, f"{name}: environment variables no setting reads: {unknown}"


def test_prometheus_scrapes_gateway_and_every_worker_kind():
    prom = yaml.safe_load((ROOT / "deploy" / "prometheus.yml").read_text())
    jobs = {j["job_name"]: j for j in prom["scrape_configs"]}
    assert jobs["gateway"]["static_configs"][0]["targets"] == ["gateway:8000"]
    found = {n for sd in jobs["workers"]["dns_sd_configs"] for n in sd["names"]}
    assert found == set(STAGES) and all(sd["port"] == 9100 for sd in jobs["workers"]["dns_sd_configs"])


def test_kubernetes_manifests_deploy_and_autoscale_each_worker_kind():
    docs = _k8s_docs()
    for d in docs:
        assert d["apiVersion"] and d["kind"] and d["metadata"]["name"]
    deployments = {d["metadata"]["name"]: d for d in docs if d["kind"] == "Deployment"}
    scaled = {d["metadata"]["name"]: d for d in docs if d["kind"] == "ScaledObject"}
    config = next(d for d in docs if d["kind"] == "ConfigMap")
    assert not set(config["data"]) - _setting_names()
    assert "hoi-gateway" in deployments
    for stage in STAGES:
        dep = deployments[f"hoi-{stage}"]
        c = dep["spec"]["template"]["spec"]["containers"][0]
        assert c["command"][c["command"].index("-Q") + 1] == stage
        assert dep["spec"]["selector"]["matchLabels"] == dep["spec"]["template"]["metadata"]["labels"]
        trig = scaled[f"hoi-{stage}"]["spec"]["triggers"][0]
        assert scaled[f"hoi-{stage}"]["spec"]["scaleTargetRef"]["name"] == f"hoi-{stage}"
        assert trig["type"] == "redis" and trig["metadata"]["listName"] == stage


def test_dockerfile_installs_the_package():
    text = (ROOT / "deploy" / "Dockerfile").read_text()
    assert "COPY shared" in text and "COPY services" in text and "pip install ." in text


def test_redis_keeps_its_data_across_restarts_and_the_gateway_runs_the_reaper():
    """Redis with its append-only file on a volume (compose and Kubernetes), so a restart strands no job; the reaper
    runs inside every gateway (services/gateway/app.py starts it), which both deployments run and restart."""
    compose = yaml.safe_load((ROOT / "docker-compose.yml").read_text())
    cmd = compose["services"]["redis"]["command"]
    assert cmd[cmd.index("--appendonly") + 1] == "yes" and cmd[cmd.index("--dir") + 1] == "/data"
    assert any(v.split(":")[0] == "redis-data" and v.split(":")[1] == "/data"
               for v in compose["services"]["redis"]["volumes"])
    assert "redis-data" in compose["volumes"]
    assert compose["services"]["gateway"]["restart"] == "unless-stopped"
    docs = _k8s_docs()
    redis = next(d for d in docs if d["kind"] == "Deployment" and d["metadata"]["name"] == "redis")
    spec = redis["spec"]["template"]["spec"]
    args = spec["containers"][0]["args"]
    assert args[args.index("--appendonly") + 1] == "yes"
    mount = spec["containers"][0]["volumeMounts"][0]
    assert mount["mountPath"] == args[args.index("--dir") + 1]
    claim = next(v for v in spec["volumes"] if v["name"] == mount["name"])["persistentVolumeClaim"]["claimName"]
    assert any(d["kind"] == "PersistentVolumeClaim" and d["metadata"]["name"] == claim for d in docs)
    gw = next(d for d in docs if d["kind"] == "Deployment" and d["metadata"]["name"] == "hoi-gateway")
    assert gw["spec"]["template"]["spec"]["containers"][0]["command"][:2] == ["uvicorn", "services.gateway.app:app"]
    from services.gateway import app as gateway

    assert any(getattr(f, "__self__", None) is gateway._Lifecycle for f in gateway.app.router.on_startup)
