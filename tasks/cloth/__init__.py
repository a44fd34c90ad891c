"""Virtual garments: built on the body at rest, simulated with newton, rendered under the recovered light."""
