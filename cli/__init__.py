"""mjca's command line (installed as the ``mjca`` console script; import name ``mjca_cli``)."""

from ._signals import install as _install_signal_handlers

# first of all, before the heavy imports: SIGTERM and a Ctrl-C while starting end on one line
_install_signal_handlers()
