"""mjca's command line (installed as the ``mjca`` console script; import name ``mjca_cli``)."""
