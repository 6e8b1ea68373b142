"""The ground station: ``ground watch | record | report | mocap-relay | command``.

Pure pieces (the fleet view, the recording format, the mocap axis mapping) live in their own
modules and are tested without sockets; :mod:`companion.ground.cli` wires them to Zenoh and UDP.
"""
