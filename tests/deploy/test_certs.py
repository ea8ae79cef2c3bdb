"""deploy/make_certs.sh: one CA, one certificate per identity, common name = identity."""

from __future__ import annotations

import shutil
import stat
import subprocess

import pytest

from tests.deploy.support import MAKE_CERTS, make_certs

IDENTITIES = ["router-camera", "router-planning", "router-realtime", "perception", "grasping",
              "planner", "control", "robot-driver", "sim", "operator", "recorder"]


def openssl(*args: str) -> str:
    return subprocess.run(["openssl", *args], check=True, capture_output=True, text=True).stdout


@pytest.fixture
def certs(deploy_certs):
    return deploy_certs


def test_every_identity_has_a_certificate_signed_by_the_ca(certs):
    verified = openssl("verify", "-CAfile", str(certs / "ca.pem"), *[str(certs / f"{i}.pem") for i in IDENTITIES])
    assert verified.count(": OK") == len(IDENTITIES)
    # per identity: subject, extensions, and a digest of the public key of both the cert and the key
    script = ('for i in "$@"; do openssl x509 -in "$i.pem" -noout -subject -nameopt oneline -ext '
              'extendedKeyUsage,basicConstraints; echo "cert $i $(openssl x509 -in "$i.pem" -noout -pubkey '
              '| sha256sum)"; echo "key $i $(openssl pkey -in "$i.key" -pubout | sha256sum)"; echo "--"; done')
    out = subprocess.run(["bash", "-c", script, "x", *IDENTITIES], cwd=certs, check=True,
                         capture_output=True, text=True).stdout.split("--\n")
    for ident, block in zip(IDENTITIES, out):
        assert f"CN = {ident}" in block
        assert "TLS Web Server Authentication, TLS Web Client Authentication" in block
        assert "CA:FALSE" in block
        digests = {line.split()[0]: line.split()[2] for line in block.splitlines() if line.startswith(("cert ", "key "))}
        assert digests["cert"] == digests["key"], f"{ident}.key does not belong to {ident}.pem"
        assert stat.S_IMODE((certs / f"{ident}.key").stat().st_mode) == 0o600


def test_router_certificates_carry_the_names_they_are_dialled_by(certs):
    for machine in ("camera", "planning", "realtime"):
        text = openssl("x509", "-in", str(certs / f"router-{machine}.pem"), "-noout", "-ext", "subjectAltName")
        for name in (f"DNS:router-{machine}", f"DNS:handover-{machine}", "DNS:localhost", "IP Address:127.0.0.1"):
            assert name in text
    assert "IP Address:10.9.9.9" in openssl("x509", "-in", str(certs / "router-planning.pem"), "-noout",
                                             "-ext", "subjectAltName")


def test_rerun_keeps_the_ca_and_existing_certificates_unless_forced(certs, tmp_path):
    out = tmp_path / "c"
    shutil.copytree(certs, out)
    ca, planner = (out / "ca.pem").read_bytes(), (out / "planner.pem").read_bytes()
    (out / "sim.pem").unlink()
    make_certs(out)
    assert (out / "ca.pem").read_bytes() == ca and (out / "planner.pem").read_bytes() == planner
    assert "OK" in openssl("verify", "-CAfile", str(out / "ca.pem"), str(out / "sim.pem"))
    make_certs(out, "--force")
    assert (out / "ca.pem").read_bytes() == ca and (out / "planner.pem").read_bytes() != planner


def test_bad_arguments_are_refused_with_a_reason(tmp_path):
    r = subprocess.run(["bash", str(MAKE_CERTS), str(tmp_path), "--san", "nobody=IP:10.0.0.1"],
                       capture_output=True, text=True)
    assert r.returncode == 2 and "unknown identity 'nobody'" in r.stderr
    r = subprocess.run(["bash", str(MAKE_CERTS)], capture_output=True, text=True)
    assert r.returncode == 2 and "DIR" in r.stdout
