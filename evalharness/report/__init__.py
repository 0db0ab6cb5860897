"""Rendering results: tables (terminal, Markdown, ...) and plots. No statistics here."""
