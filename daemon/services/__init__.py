"""The protocol-v1 services: one method per key, each ``request dict -> reply dict``.

The table ``Services.TABLE`` (and ``PATTERNS`` for wildcard keys) names each service's request and reply schema; the server
validates requests against the first before calling and (with ``check_replies``)
replies against the second before sending.

One module per service group: :mod:`.robots` (info, describe, ik), :mod:`.demos` (demos and recording),
:mod:`.models`, :mod:`.plans` (plan, check, stored plans), :mod:`.motion` (execute, cancel, retarget),
:mod:`.scene`, :mod:`.refine`; :mod:`.base` holds what they share and :mod:`.table` the table.
"""

from .base import ACTIVE, ServiceBase
from .demos import DemoServices
from .models import ModelServices
from .motion import MotionServices
from .plans import PlanServices
from .refine import RefineServices
from .robots import RobotServices
from .scene import SceneServices
from .table import ServiceTable


class Services(ServiceTable, RobotServices, DemoServices, ModelServices, PlanServices, MotionServices,
               SceneServices, RefineServices, ServiceBase):
    """Every service of protocol v1, one method per key (``TABLE`` / ``PATTERNS`` name them)."""


__all__ = ["ACTIVE", "Services"]
