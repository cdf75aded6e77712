"""nfwm: neural fields as world models.

Motor-gated neural fields, the VAE-LSTM and ConvLSTM baselines, three worlds
(ballistic, puck, arm catching), and the experiments, statistics and figures of
"Neural Fields as World Models".
"""

__version__ = "0.1.0"
