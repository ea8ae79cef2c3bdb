"""Fixtures of the deployment tests: one set of certificates per test session."""

from __future__ import annotations

import pytest

from tests.deploy.support import make_certs


@pytest.fixture(scope="session")
def deploy_certs(tmp_path_factory):
    """CA + every identity, made by deploy/make_certs.sh (planning router also valid for 10.9.9.9)."""
    return make_certs(tmp_path_factory.mktemp("certs") / "out", "--san", "router-planning=IP:10.9.9.9")
