"""docker-compose.yml: valid against the Compose Specification, and wired the way the manual says.

Docker cannot run in CI, so the file is checked against the compose-spec JSON schema
(vendored in tests/ops/compose-spec/ with its licence) and its app command is parsed by
the real ``clear-study`` argument parser. The proxy's Caddyfile is checked by Caddy itself
(``caddy adapt``): automatic HTTPS for ``DOMAIN``, forwarding to the app.
"""

from __future__ import annotations

import ipaddress
import json
import os
import re
import subprocess
from pathlib import Path

import jsonschema
import pytest
import yaml

from app.cli import build_parser
from app.core.config import Settings

ROOT = Path(__file__).resolve().parents[2]
SCHEMA = Path(__file__).with_name("compose-spec") / "compose-spec.json"
CADDY = "/usr/bin/caddy"


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load((ROOT / "docker-compose.yml").read_text())


def defaults(text: str) -> str:
    """``text`` with each ``${VAR:-default}`` replaced by its default, as Compose does when VAR is unset."""
    return re.sub(r"\$\{[A-Z_]+:-([^}]*)\}", r"\1", text)


def test_the_compose_file_is_valid_against_the_compose_specification(compose):
    validator = jsonschema.Draft7Validator(json.loads(SCHEMA.read_text()))
    errors = sorted(validator.iter_errors(compose), key=lambda e: list(e.path))
    assert not errors, "; ".join(f"{'/'.join(map(str, e.path))}: {e.message}" for e in errors)


def test_the_schema_check_catches_a_broken_compose_file(compose):
    broken = {**compose, "services": {**compose["services"], "app": {**compose["services"]["app"], "ports": "80"}}}
    misspelt = {**compose, "services": {**compose["services"], "proxy": {**compose["services"]["proxy"],
                                                                         "volume": []}}}
    validator = jsonschema.Draft7Validator(json.loads(SCHEMA.read_text()))
    assert not validator.is_valid(broken)
    assert not validator.is_valid(misspelt)


def test_only_the_proxy_is_reachable_from_outside(compose):
    services = compose["services"]
    assert set(services) == {"db", "app", "proxy"}
    assert [p for name, s in services.items() for p in s.get("ports", []) if name != "proxy"] == []
    assert services["proxy"]["ports"] == ["80:80", "443:443", "443:443/udp"]
    assert compose["networks"]["backend"]["internal"] is True
    assert services["db"]["networks"] == ["backend"]


def test_the_proxy_is_configured_by_one_domain_variable(compose):
    proxy = compose["services"]["proxy"]
    assert proxy["environment"]["DOMAIN"].startswith("${DOMAIN:?")
    assert "./app/caddy:/etc/caddy:ro" in proxy["volumes"]
    assert proxy["environment"]["UPSTREAM"] == "app:8000"


def test_the_app_trusts_forwarded_headers_from_the_proxy_only(compose):
    app, proxy = compose["services"]["app"], compose["services"]["proxy"]
    proxy_ip = ipaddress.ip_address(proxy["networks"]["edge"]["ipv4_address"])
    subnet = ipaddress.ip_network(compose["networks"]["edge"]["ipam"]["config"][0]["subnet"])
    assert proxy_ip in subnet
    assert app["environment"]["FORWARDED_ALLOW_IPS"] == str(proxy_ip)


def test_the_app_runs_several_workers_on_postgresql_in_production(compose):
    app = compose["services"]["app"]
    command = [defaults(str(word)) for word in app["command"]]
    assert command[0] == "clear-study"
    args = build_parser().parse_args(command[1:])
    assert args.command == "serve" and args.host == "0.0.0.0" and args.port == 8000
    assert args.workers == 4
    env = app["environment"]
    assert env["DATABASE_URL"].startswith("postgresql+psycopg://clear:${POSTGRES_PASSWORD}@db:5432/")
    assert env["ENVIRONMENT"] == "production"
    assert env["ADMIN_TOKEN"].startswith("${ADMIN_TOKEN:?") and env["PSEUDONYM_SECRET"].startswith("${PSEUDONYM_SECRET:?")
    assert app["depends_on"]["db"]["condition"] == "service_healthy"


def caddy_adapt(caddyfile: Path, env: dict[str, str]) -> dict:
    done = subprocess.run([CADDY, "adapt", "--config", str(caddyfile), "--adapter", "caddyfile"],
                          capture_output=True, text=True, timeout=60, env={**os.environ, **env})
    assert done.returncode == 0, done.stderr
    return json.loads(done.stdout)


def test_caddy_reads_the_production_caddyfile_as_automatic_https_for_the_domain():
    config = caddy_adapt(ROOT / "app" / "caddy" / "Caddyfile", {"DOMAIN": "study.example.org", "UPSTREAM": "app:8000"})
    (server,) = config["apps"]["http"]["servers"].values()
    assert server["listen"] == [":443"]
    # below the app's own bound by room for the forwarded headers Caddy adds
    assert server["max_header_bytes"] == 15 * 1024 and Settings.model_fields["MAX_HEADER_BYTES"].default - 15 * 1024 == 1024
    (route,) = server["routes"]
    assert route["match"] == [{"host": ["study.example.org"]}]
    handlers = [h for r in route["handle"][0]["routes"] for h in r["handle"]]
    assert {"handler": "reverse_proxy", "upstreams": [{"dial": "app:8000"}]} in handlers
    assert any(h["handler"] == "headers" and "Strict-Transport-Security" in h["response"]["set"] for h in handlers)
    # no "tls" app with an internal issuer: the certificate comes from a public ACME CA
    assert "tls" not in config["apps"]
    assert "logs" not in server and "logging" not in config


def test_the_app_serves_your_own_study_file_mounted_read_only(compose):
    """docs/study/launch-prolific.md: STUDY_DIR (required) is mounted read-only at /study and
    STUDY_FILE names STUDY_NAME in it; the page names the same variables and mount."""
    app = compose["services"]["app"]
    (mount,) = [v for v in app["volumes"] if v.endswith(":/study:ro")]
    assert mount.startswith("${STUDY_DIR:?")
    assert app["environment"]["STUDY_FILE"] == "/study/${STUDY_NAME:-study.toml}"
    # with the shipped studies' directory as STUDY_DIR, the file the container reads is that study
    from pipeline.study import load_study

    inside = app["environment"]["STUDY_FILE"].replace("${STUDY_NAME:-study.toml}", "paper.toml")
    assert load_study(ROOT / "pipeline" / "studies" / inside.removeprefix("/study/")).id == "clear-paper-6x6"
    for name in ("launch-prolific.md", "launch-connect.md"):
        page = (ROOT / "docs" / "study" / name).read_text(encoding="utf-8")
        assert "STUDY_DIR=./studies" in page and "STUDY_NAME=my-study.toml" in page, name
        assert "STUDY_FILE=/study/$STUDY_NAME" in page or "launch-prolific.md#3-deploy-it-with-your-study-file" in page, name
