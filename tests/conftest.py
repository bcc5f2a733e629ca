"""Suite-wide set-up."""

import signal

# A suite started in the background of a non-interactive shell (`./scripts/test.sh &`, some CI runners) inherits
# SIGINT ignored, and exec passes SIG_IGN on to every child: the tests that Ctrl-C a trainer or a sweep would
# then wait forever. A Python handler here is reset to the default in each child, so they see Ctrl-C again.
if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
    signal.signal(signal.SIGINT, signal.default_int_handler)
