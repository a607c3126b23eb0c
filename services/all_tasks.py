"""Every stage's tasks in one app, for a worker that consumes all queues (`hoi bench service`, small setups)."""
from .flow.tasks import flow_chunk  # noqa: F401
from .inpainting.tasks import inpainting_chunk  # noqa: F401
from .masking.tasks import masking_chunk  # noqa: F401
from .memory.tasks import memory_chunk  # noqa: F401
from .queue import app  # noqa: F401
from .reconstruction.tasks import reconstruction_chunk  # noqa: F401
