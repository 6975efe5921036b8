"""Imported first by the forkserver of the solve pools (``set_forkserver_preload``), and by nothing else:
the forkserver then ends with the batch command that started it, and its workers with it."""
from .lifetime import init_forkserver

init_forkserver()
