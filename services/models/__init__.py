"""The models every study uses: the Fig. 2 steering CNNs, the perception encoder-decoder
(no skip connections) and the latent control module; checkpoints carry their config."""
