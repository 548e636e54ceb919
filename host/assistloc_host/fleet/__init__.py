"""The fleet: fingerprint sharing over MQTT, VDA 5050, the ACL, and an embedded broker."""
from .acl import Rule, fleet_rules, render_mosquitto_acl
from .broker import EmbeddedBroker
from .mqtt import BrokerAddress
from .sharing import FingerprintReplica, ReplicaSubscriber, TileOutbox, TilePublisher

__all__ = ["BrokerAddress", "EmbeddedBroker", "FingerprintReplica", "ReplicaSubscriber", "Rule", "TileOutbox",
           "TilePublisher", "fleet_rules", "render_mosquitto_acl"]
