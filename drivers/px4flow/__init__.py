"""PX4Flow optical-flow + sonar over MAVLink: flow.py (pure conversions), mavlink_framing.py (sans-IO
MAVLink v1/v2 framer that drops one byte on a bad CRC), codec.py (messages -> FlowSample, pymavlink
for the message definitions only), link.py (asyncio serial transport)."""
