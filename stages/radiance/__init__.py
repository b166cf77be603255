"""The relightable garment radiance field as a library: encoding, field, volume rendering,
shading, training loop, light tables, image metrics and model files. The `nerf` stage trains and
evaluates it; other stages (rendering) load its `model.pt` through `model_io.load_model`."""
