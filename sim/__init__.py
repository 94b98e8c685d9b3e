"""Software in the loop: motion sources, sensor models and emulated devices on the real wire protocols."""
