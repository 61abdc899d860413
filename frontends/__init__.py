"""Source-language frontends: each parses text into the program IR (spidp.ir)."""
