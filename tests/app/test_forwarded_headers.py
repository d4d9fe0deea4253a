"""FORWARDED_ALLOW_IPS: the reverse proxy's addresses, validated, and handed to uvicorn by `serve`.

The behaviour behind a real proxy (Caddy, HTTPS) is tested in tests/ops/test_https_proxy.py.
"""

from __future__ import annotations

import pytest
import uvicorn

from app.cli import main
from app.core.config import load_settings
from app.throwaway_postgres import free_port


@pytest.mark.parametrize("value", ["127.0.0.1,::1", "172.30.0.10", "10.0.0.0/24, fd00::/8"])
def test_addresses_and_networks_are_accepted(value):
    assert load_settings(FORWARDED_ALLOW_IPS=value).FORWARDED_ALLOW_IPS == value


@pytest.mark.parametrize("value", ["*", "10.0.0.300", "proxy.example.org", "127.0.0.1,"])
def test_anything_else_is_refused_in_one_line(value):
    with pytest.raises(ValueError, match=r"^settings: FORWARDED_ALLOW_IPS: not an IP address or network: "):
        load_settings(FORWARDED_ALLOW_IPS=value)


def test_the_default_trusts_the_loopback_proxy_only():
    assert load_settings().FORWARDED_ALLOW_IPS == "127.0.0.1,::1"


def test_serve_refuses_a_bad_value_with_exit_code_2(monkeypatch, tmp_path, capsys):
    monkeypatch.setenv("DATA_DIR", str(tmp_path))
    monkeypatch.setenv("FORWARDED_ALLOW_IPS", "*")
    assert main(["serve", "--placeholder-videos", "--port", str(free_port())]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "settings: FORWARDED_ALLOW_IPS: not an IP address or network: '*'"


def test_serve_hands_the_proxy_addresses_to_uvicorn(monkeypatch, tmp_path):
    seen: dict = {}
    monkeypatch.setattr(uvicorn, "run", lambda app, **options: seen.update(options))
    monkeypatch.setenv("DATA_DIR", str(tmp_path))
    monkeypatch.setenv("FORWARDED_ALLOW_IPS", "172.30.0.10")
    for name in ("DATABASE_URL", "MEDIA_DIR", "STUDY_FILE", "ADMIN_TOKEN", "ENVIRONMENT"):
        monkeypatch.delenv(name, raising=False)
    assert main(["serve", "--placeholder-videos", "--port", str(free_port())]) == 0
    assert seen["proxy_headers"] is True
    assert seen["forwarded_allow_ips"] == "172.30.0.10"
