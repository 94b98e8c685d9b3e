"""Against a real flight controller: runs only when COMPANIOND_FC_PORT names its serial device."""

from __future__ import annotations

import asyncio
import os

import pytest

from companiond.clock import SystemClock
from drivers.fc.link import FcLink, FcLinkSettings
from drivers.fc.messages import Param

PORT = os.environ.get("COMPANIOND_FC_PORT")
pytestmark = [pytest.mark.hardware, pytest.mark.skipif(not PORT, reason="set COMPANIOND_FC_PORT to a real FC")]


def test_real_fc_handshakes_streams_500_hz_and_answers_parameters():
    async def main():
        async with FcLink(FcLinkSettings(port=PORT, baud=int(os.environ.get("COMPANIOND_FC_BAUD", "921600"))),
                          SystemClock()) as link:
            ack = await link.handshake()
            subscription = link.subscribe_imu(maxlen=10_000)
            samples = []
            async for sample in subscription:
                samples.append(sample)
                if len(samples) == 1000:
                    break
            timeout_ms = await link.get_param(Param.COMMAND_TIMEOUT_MS)
            return ack, samples, timeout_ms, link.stats()

    ack, samples, timeout_ms, stats = asyncio.run(main())
    span_s = (samples[-1].t_fc_us - samples[0].t_fc_us) / 1e6
    assert ack.imu_rate_hz == 500
    assert 999 / span_s == pytest.approx(500, rel=0.02)
    assert 100 <= timeout_ms <= 2000
    assert stats["rx"]["crc_errors"] == 0
