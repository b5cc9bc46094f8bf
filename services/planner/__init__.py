"""HTN planning with hard timeouts: Plan, ListDomains."""
