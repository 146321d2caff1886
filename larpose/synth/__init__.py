"""The offline retail benchmark: textured indoor scenes ray-cast into 7Scenes layout."""
