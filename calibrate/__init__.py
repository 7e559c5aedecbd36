"""startrack.calibrate"""
