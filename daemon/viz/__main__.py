"""``python -m daemon.viz``: the logging process (:func:`daemon.viz.worker.worker`)."""

import logging

from .scheduling import priority
from .worker import worker

if __name__ == "__main__":
    logging.basicConfig(level=logging.WARNING)
    worker(idle=priority())
