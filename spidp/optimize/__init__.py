"""SPI-DP's outer loop: Adam over the free parameters through the shadow program."""
