"""The models every study uses: the Fig. 2 steering CNNs, the perception encoder-decoder
(no skip connections) and the latent control module, their training, the content-addressed
model cache and checkpoints that carry their config. May import runtime and core; knows
nothing of the simulator or the bus."""
