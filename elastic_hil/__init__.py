"""The one place that wires the pieces: the ``elastic-hil`` command line and the HIL app.

``gateway`` and ``virtual_robot`` never import each other; only this package sees both.
"""
