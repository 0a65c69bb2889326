"""The UniTT-Stereo service: HTTP API, training jobs and the Gradio UI around `model`."""
