"""Device I/O: one package per device, each a pure codec plus a thin asyncio adapter."""
