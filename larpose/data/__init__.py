"""Dataset formats: 7Scenes folders, the reference CSV labels, Cambridge Landmarks, scene lists."""
