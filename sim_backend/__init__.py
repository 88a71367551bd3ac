"""pymunk worlds that implement the driver contracts: the rod, string, string_floor and cloth scenes."""
