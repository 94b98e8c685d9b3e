"""The Asus Xtion depth camera: OpenNI2 (the real device, or its Dummy) or the simulator's emulated stream."""
