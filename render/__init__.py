"""startrack.render"""
