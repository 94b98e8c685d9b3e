"""Flight-controller serial protocol (docs/fc-protocol.md): codec in protocol.py, transport in link.py."""
