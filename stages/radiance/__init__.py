"""The relightable garment radiance field as a library: encoding, field, volume rendering,
shading, training set-up and loop, light tables, image metrics, test-view evaluation and model
files. The `nerf` stage trains and evaluates it; other stages (rendering) load its `model.pt`
through `model_io.load_model`."""
