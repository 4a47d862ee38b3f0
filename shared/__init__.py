"""What trainer and car must agree on: units, vehicle model, feedback linearization, tracks,
observation layout, belief message and topic table. numpy only: never import torch here."""
