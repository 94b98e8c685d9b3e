"""PX4Flow optical-flow + sonar over MAVLink: flow.py (pure conversions), codec.py (pymavlink as a
codec), link.py (asyncio serial transport)."""
