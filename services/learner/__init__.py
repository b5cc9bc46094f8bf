"""Offline learning of generalized HTN domains: Learn, Status, GetDomains."""
