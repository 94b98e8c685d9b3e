"""State estimation (paper section IV). Pure: samples and dt in, estimates out; no I/O, no clock."""
