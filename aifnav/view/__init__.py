"""The navigation loop in Foxglove: ``channels`` (live and MCAP), ``replay`` (read an MCAP back,
draw it)."""
