"""Stereo data: file readers and writers, dataset layouts, training augmentation."""
