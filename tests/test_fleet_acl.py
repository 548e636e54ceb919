"""The fleet ACL rules: matching, subscription containment, and the rendered Mosquitto file."""
from pathlib import Path

import pytest

from assistloc_host.fleet.acl import (READ, WRITE, allowed, filter_within, fleet_rules, render_mosquitto_acl,
                                      subscription_allowed, topic_matches)
from assistloc_host.fleet.mqtt import BrokerAddress

RULES = fleet_rules("default")
TILE = "assistloc/default/fingerprints/100/0/0"


@pytest.mark.parametrize("user, access, topic, ok", [
    ("lead", WRITE, TILE, True),
    ("r1", WRITE, TILE, False),
    ("r1", READ, TILE, True),
    ("r1", READ, "assistloc/other/fingerprints/100/0/0", False),
    ("r1", WRITE, "uagv/v2/acme/r1/state", True),
    ("r1", WRITE, "uagv/v2/acme/r2/state", False),
    ("r1", READ, "uagv/v2/acme/r1/order", True),
    ("r1", READ, "uagv/v2/acme/r2/order", False),
    ("r1", WRITE, "uagv/v2/acme/r1/order", False),
    ("master", WRITE, "uagv/v2/acme/r7/order", True),
    ("master", READ, "uagv/v2/acme/r7/state", True),
    ("master", WRITE, TILE, False),
    ("r+", WRITE, "uagv/v2/acme/r+/state", False),      # a wildcard user name gets no pattern rules
    (None, READ, TILE, False),
])
def test_access(user, access, topic, ok):
    assert allowed(RULES, user, access, topic) is ok


def test_subscriptions_must_lie_inside_a_readable_rule():
    assert subscription_allowed(RULES, "r1", "assistloc/default/fingerprints/+/+/+")
    assert subscription_allowed(RULES, "r1", "assistloc/default/range-errors/+/+/+")
    assert allowed(RULES, "lead", WRITE, "assistloc/default/range-errors/3/0/-1")
    assert not allowed(RULES, "r1", WRITE, "assistloc/default/range-errors/3/0/-1")
    assert subscription_allowed(RULES, "r1", "assistloc/default/magnetic/+/+/+")
    assert allowed(RULES, "lead", WRITE, "assistloc/default/magnetic/x/0/-1")
    assert not allowed(RULES, "r1", WRITE, "assistloc/default/magnetic/x/0/-1")
    assert allowed(RULES, "lead", WRITE, "assistloc/default/occupancy/map")
    assert not allowed(RULES, "r1", WRITE, "assistloc/default/occupancy/map")
    assert subscription_allowed(RULES, "r1", "assistloc/default/occupancy/map")
    assert subscription_allowed(RULES, "r1", "uagv/v2/acme/r1/order")
    assert not subscription_allowed(RULES, "r1", "uagv/v2/+/+/order")
    assert not subscription_allowed(RULES, "r1", "#")
    assert subscription_allowed(RULES, "master", "uagv/v2/#")
    assert filter_within("a/+/c", "a/#") and not filter_within("a/#", "a/+") and not topic_matches("a/+", "a/b/c")


def test_checked_in_acl_file_is_the_rendered_rules():
    text = render_mosquitto_acl(RULES)
    assert (Path(__file__).parent.parent / "tools" / "mosquitto" / "acl").read_text() == text
    assert "user lead\ntopic readwrite assistloc/default/fingerprints/#" in text
    assert "pattern write uagv/v2/+/%u/state" in text


def test_broker_url():
    assert BrokerAddress.from_url("mqtt://r1:p%40ss@broker.local:1884") == BrokerAddress("broker.local", 1884, "r1",
                                                                                           "p@ss")
    with pytest.raises(ValueError, match="mqtt://"):
        BrokerAddress.from_url("http://x")


@pytest.mark.parametrize("client_id, user, ok", [
    ("r1", "r1", True),
    ("acme-r1", "r1", True),          # the VDA 5050 client's manufacturer-serial
    ("r1-tiles", "r1", True),
    ("lead", "r1", False),            # issue 15: r1 taking the lead's client id
    ("r1-lead", "r1", False),         # names two users: belongs to neither
    ("acme-r11", "r1", False),
    ("", "r1", False),
    ("master", "master", True),
])
def test_client_ids_are_bound_to_their_user(client_id, user, ok):
    from assistloc_host.fleet.broker import client_id_allowed

    assert client_id_allowed(client_id, user, ["lead", "master", "r1", "r11"]) is ok
