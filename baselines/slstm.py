"""S-LSTM: the CS-LSTM encoder-decoder with fully connected social pooling (the "S-LSTM" row of
Deo & Trivedi 2018's tables; after Alahi et al.'s Social LSTM).

The neighbours' LSTM states on the 13 x 3 grid are flattened and pooled by one fully connected
layer (output width = the convolutional pooling's, 80 on the 13 x 3 grid; the paper gives no
size) instead of convolutions. Unimodal bivariate Gaussian output; same sizes and training
schedule as CS-LSTM (see baselines.cslstm).
"""

from __future__ import annotations

from baselines.cslstm import SocialLSTMPredictor


class SLSTM(SocialLSTMPredictor):
    name = "slstm"
    in_default_run = True
    description = "S-LSTM: LSTM encoder-decoder with fully connected social pooling on the 13x3 grid"
    pooling, maneuvers = "fc", False
