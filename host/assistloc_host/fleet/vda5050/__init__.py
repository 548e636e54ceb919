"""VDA 5050 v2.0: the AGV-side core, its paho shell, and the official schemas."""
from .agent import NavGoal, Outgoing, RobotStatus, Vda5050Agent
from .client import Vda5050Client
from .schemas import SchemaNotFoundError, Vda5050Schemas, find_node_tools, schema_dir

__all__ = ["NavGoal", "Outgoing", "RobotStatus", "SchemaNotFoundError", "Vda5050Agent", "Vda5050Client",
           "Vda5050Schemas", "find_node_tools", "schema_dir"]
