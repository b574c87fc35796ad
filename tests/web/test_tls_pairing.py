"""TLS from the configured certificate and key, and the pairing link printed once on the console."""

from __future__ import annotations

import shutil
import ssl
import subprocess

import httpx
import pytest

from agent.config import load_config
from agent.daemon import Agent
from agent.errors import ConfigError

from .conftest import write_rig


def rig_with(tmp_path, web_extra: str):
    path = write_rig(tmp_path)
    text = path.read_text().replace("[web]\nenabled = true", "[web]\nenabled = true\n" + web_extra)
    path.write_text(text)
    return load_config(path)


@pytest.fixture()
def certificate(tmp_path):
    if shutil.which("openssl") is None:
        pytest.skip("openssl not installed")
    cert, key = tmp_path / "cert.pem", tmp_path / "key.pem"
    subprocess.run(
        [
            "openssl",
            "req",
            "-x509",
            "-newkey",
            "rsa:2048",
            "-nodes",
            "-days",
            "2",
            "-subj",
            "/CN=rig",
            "-addext",
            "subjectAltName=IP:127.0.0.1",
            "-keyout",
            str(key),
            "-out",
            str(cert),
        ],
        check=True,
        capture_output=True,
    )
    return cert, key


def test_tls_serves_https_with_a_secure_cookie(tmp_path, certificate):
    cert, key = certificate
    agent = Agent(rig_with(tmp_path, f'tls_cert = "{cert}"\ntls_key = "{key}"'))
    agent.start()
    try:
        url = agent.web.url
        assert url.startswith("https://")
        with httpx.Client(base_url=url, verify=ssl.create_default_context(cafile=str(cert)), timeout=10) as c:
            assert c.get("/api/health").json()["ok"] is True
            assert c.get("/api/status").status_code == 401
            r = c.post("/api/pair", json={"token": agent.web.token})
            assert "secure" in r.headers["set-cookie"].lower()
        with pytest.raises(httpx.HTTPError):  # plain HTTP on the TLS port gets nothing useful
            r = httpx.get(url.replace("https://", "http://") + "/api/health", timeout=5)
            r.raise_for_status()
    finally:
        agent.shutdown()


def test_tls_needs_both_files(tmp_path, certificate):
    cert, _ = certificate
    with pytest.raises(ConfigError, match="web.tls_key: give both tls_cert and tls_key"):
        rig_with(tmp_path, f'tls_cert = "{cert}"')  # refused with the rig file, before anything opens


def test_missing_tls_file_is_a_config_error_and_the_unshown_token_is_dropped(tmp_path, certificate):
    cert, _ = certificate
    token_file = tmp_path / "token"
    agent = Agent(
        rig_with(
            tmp_path, f'tls_cert = "{cert}"\ntls_key = "{tmp_path}/nope.pem"\ntoken_file = "{token_file}"'
        )
    )
    with pytest.raises(ConfigError, match="web.tls_key: no such file"):
        agent.start()
    agent.shutdown()
    assert not token_file.exists()  # never printed, so the next start makes and prints a new one


def test_pairing_link_and_qr_are_printed_once(tmp_path, capsys):
    token_file = tmp_path / "secret" / "token"
    config = rig_with(tmp_path, f'token_file = "{token_file}"')
    first = Agent(config)
    first.start()
    try:
        link = first.web.pairing_url
    finally:
        first.shutdown()
    shown = capsys.readouterr().err
    assert link in shown and "/pair#token=" in link
    assert "█" in shown or "▀" in shown  # the QR code
    assert token_file.read_text().strip() == first.web.token
    second = Agent(config)
    second.start()
    try:
        assert second.web.token == first.web.token  # kept across restarts
    finally:
        second.shutdown()
    assert first.web.token not in capsys.readouterr().err
