"""Fixtures of the network-namespace tests: skipped, with the reason, where they cannot run."""

from __future__ import annotations

import pytest

from tests.deploy.support import make_certs
from tests.distributed.netns import Cluster, netns_unavailable


@pytest.fixture(scope="session")
def netns_certs(tmp_path_factory):
    why_not = netns_unavailable()
    if why_not:
        pytest.skip(why_not)
    return make_certs(tmp_path_factory.mktemp("certs") / "out")


@pytest.fixture
def cluster(tmp_path, netns_certs):
    """Three namespaces with their routers up; torn down after the test whatever happens."""
    with Cluster(tmp_path, netns_certs) as c:
        c.start_routers()
        yield c
