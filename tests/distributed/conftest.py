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


@pytest.fixture(scope="module")
def cluster(tmp_path_factory, netns_certs):
    """Three namespaces with their routers up, shared by a module's tests (each uses its own
    cell); torn down after the module whatever happens."""
    with Cluster(tmp_path_factory.mktemp("netns"), netns_certs) as c:
        c.start_routers()
        yield c


@pytest.fixture
def pipeline(cluster):
    """pipeline(cell) -> a Pipeline on the module's cluster, stopped after the test."""
    from tests.distributed.pipeline import Pipeline

    made = []

    def make(cell: str, **kw) -> Pipeline:
        p = Pipeline(cluster, cell, **kw)
        made.append(p)
        return p

    yield make
    for p in made:
        p.close()
