"""A plugin whose import fails: the CLI must list it as broken and keep working."""

raise ImportError("testplugin_broken needs a package that is not installed (on purpose)")
