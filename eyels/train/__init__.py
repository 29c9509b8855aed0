"""The segmenter's training side: dataset generation, training frames, training and evaluation."""
