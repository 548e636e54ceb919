"""Host side of the wire: fast codec, serial link, device clock."""
