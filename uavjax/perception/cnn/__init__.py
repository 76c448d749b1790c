"""The crack / no-crack tile classifier: network, training data, training and evaluation."""
