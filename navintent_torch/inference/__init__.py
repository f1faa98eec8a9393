"""Online inference: the belief container, random streams, control interpolation, resampling,
goal proposals, the filter (and where its Bayes step runs fused), the PF/BF predictors, the noise
bank a forecast may start from, and the prediction containers.
"""
