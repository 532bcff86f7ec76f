"""The application room: what a user runs — the ``sdca`` command line and the analysis of camera images.

Lives here: ``cli`` (the ``sdca`` entry point), ``commands/`` (one module per subcommand), ``analytics``
(people in metres, risk, compliance, reports and pictures), ``allocator`` (the programs' memory policy).

May import: everything below it (geometry, network, data, evaluation, training). Nothing imports it but
the entry points.
"""
