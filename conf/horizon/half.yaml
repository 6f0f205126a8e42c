# @package planner
horizon: half
