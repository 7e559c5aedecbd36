"""startrack.centroid"""
