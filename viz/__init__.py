"""viz: every Rerun call of the project and the review of a run.

``RunLogger`` (one per process, one recording id per run), the agents' logging hooks, the
default blueprint, and ``swarm-review``. Only entry points import viz: domain code returns
data and never logs.
"""

from .agent_hooks import RerunAgentHooks
from .review import review
from .rerun_log import APPLICATION_ID, RunLogger, blueprint, covariance_ellipse

__all__ = ["APPLICATION_ID", "RerunAgentHooks", "RunLogger", "blueprint", "covariance_ellipse", "review"]
