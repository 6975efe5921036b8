"""The command line (``policy-tools``): the layer above ``policy_tools`` and ``sim_bridge`` that parses options,
calls both packages and prints what they did.  Nothing below imports from here."""
