"""`mavrl log report`: one self-contained HTML page per flight log, for the pilot after the flight.

metadata.py  what a flight log's metadata says about the mission (written at the start, read here)
data.py      the log read into arrays, one pass (FlightData)
figures.py   the plots (matplotlib, inline SVG)
thumbs.py    depth frames and reconstructions as inline PNG thumbnails
page.py      the HTML page: sections, summary block, event timeline
"""
