"""Live capture over the network: the wire protocol, the server and the replay client.

``protocol`` parses and encodes the messages (``docs/live-protocol.md``), ``align`` puts the
sensor streams onto the 60 fps frame clock, ``server`` runs the streaming engine for each
source and publishes poses, ``replay`` streams a Recording as simulated live sensors.
"""
