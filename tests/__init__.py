"""The test suite. Its two pytest-xdist workers share the machine's cores, so each process
(the workers and every process they start, which inherits this) runs one intra-op thread:
threads of one process then never wait on a core that another process holds."""

import os

os.environ.setdefault("OMP_NUM_THREADS", "1")
