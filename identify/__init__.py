"""startrack.identify"""
