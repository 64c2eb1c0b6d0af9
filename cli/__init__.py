"""Command-line front end of ctfix (typer + rich): parses, calls ctfix, reports."""
