"""Class-typical object sizes and how each receptacle class holds what it holds.

Sizes are full extents (width, height, depth) in metres, typical of AI2-THOR's assets; they
only need to be plausible and fixed, so that rendered frames are consistent step to step."""

from __future__ import annotations

SIZES: dict[str, tuple[float, float, float]] = {
    "AlarmClock": (0.15, 0.1, 0.08),
    "Apple": (0.09, 0.09, 0.09),
    "AppleSliced": (0.09, 0.08, 0.03),
    "BaseballBat": (0.07, 0.07, 0.85),
    "BasketBall": (0.24, 0.24, 0.24),
    "Book": (0.2, 0.04, 0.26),
    "Boots": (0.25, 0.35, 0.3),
    "Bowl": (0.18, 0.08, 0.18),
    "Box": (0.4, 0.3, 0.3),
    "Bread": (0.25, 0.12, 0.14),
    "BreadSliced": (0.12, 0.11, 0.02),
    "ButterKnife": (0.2, 0.02, 0.03),
    "Candle": (0.08, 0.15, 0.08),
    "CD": (0.12, 0.01, 0.12),
    "CellPhone": (0.07, 0.01, 0.14),
    "Cloth": (0.3, 0.02, 0.3),
    "CreditCard": (0.08, 0.01, 0.05),
    "Cup": (0.09, 0.11, 0.09),
    "DishSponge": (0.1, 0.04, 0.06),
    "Egg": (0.05, 0.07, 0.05),
    "EggCracked": (0.07, 0.02, 0.07),
    "Fork": (0.2, 0.02, 0.03),
    "Glassbottle": (0.08, 0.3, 0.08),
    "HandTowel": (0.3, 0.4, 0.04),
    "Kettle": (0.22, 0.25, 0.2),
    "KeyChain": (0.06, 0.02, 0.06),
    "Knife": (0.3, 0.02, 0.04),
    "Ladle": (0.3, 0.08, 0.09),
    "Laptop": (0.35, 0.03, 0.25),
    "Lettuce": (0.2, 0.17, 0.2),
    "LettuceSliced": (0.18, 0.15, 0.03),
    "Mug": (0.12, 0.1, 0.09),
    "Newspaper": (0.3, 0.02, 0.25),
    "Pan": (0.3, 0.07, 0.45),
    "Pen": (0.15, 0.02, 0.02),
    "Pencil": (0.15, 0.02, 0.02),
    "PepperShaker": (0.05, 0.1, 0.05),
    "Pillow": (0.5, 0.15, 0.35),
    "Plate": (0.25, 0.03, 0.25),
    "Plunger": (0.12, 0.45, 0.12),
    "Pot": (0.3, 0.18, 0.3),
    "Potato": (0.1, 0.07, 0.07),
    "PotatoSliced": (0.08, 0.06, 0.02),
    "RemoteControl": (0.05, 0.02, 0.17),
    "SaltShaker": (0.05, 0.1, 0.05),
    "SoapBar": (0.08, 0.03, 0.05),
    "SoapBottle": (0.08, 0.2, 0.08),
    "Spatula": (0.3, 0.03, 0.07),
    "Spoon": (0.2, 0.02, 0.04),
    "SprayBottle": (0.1, 0.25, 0.07),
    "Statue": (0.12, 0.25, 0.12),
    "TennisRacket": (0.3, 0.04, 0.65),
    "TissueBox": (0.2, 0.12, 0.12),
    "ToiletPaper": (0.11, 0.11, 0.11),
    "Tomato": (0.08, 0.07, 0.08),
    "TomatoSliced": (0.08, 0.07, 0.02),
    "Towel": (0.4, 0.6, 0.05),
    "Vase": (0.15, 0.3, 0.15),
    "Watch": (0.05, 0.02, 0.05),
    "WateringCan": (0.3, 0.25, 0.15),
    "WineBottle": (0.08, 0.32, 0.08),
    "DeskLamp": (0.25, 0.45, 0.25),
    "FloorLamp": (0.4, 1.6, 0.4),
    "Faucet": (0.1, 0.25, 0.2),
    "LightSwitch": (0.08, 0.12, 0.03),
    "StoveKnob": (0.05, 0.05, 0.05),
    "Television": (1.0, 0.6, 0.1),
    "Toaster": (0.3, 0.2, 0.2),
    "Window": (1.0, 1.0, 0.05),
}
DEFAULT_SIZE = (0.15, 0.15, 0.15)

# How a receptacle class holds objects, which decides its box:
#   surface: stands on the floor, objects rest on its top (tables, counters, beds, sofas)
#   container: objects inside its box (cabinets, fridges, drawers, basins, bins)
#   shelf: a thin plank at its height; hanger: a small wall-mounted holder
RECEPTACLE_KIND: dict[str, str] = {
    "ArmChair": "surface",
    "Bed": "surface",
    "Cart": "surface",
    "Chair": "surface",
    "CoffeeTable": "surface",
    "CounterTop": "surface",
    "Desk": "surface",
    "DiningTable": "surface",
    "Dresser": "surface",
    "Ottoman": "surface",
    "SideTable": "surface",
    "Sofa": "surface",
    "Toilet": "surface",
    "StoveBurner": "shelf",
    "Shelf": "shelf",
    "CoffeeMachine": "surface",
    "Cabinet": "container",
    "Drawer": "container",
    "Fridge": "container",
    "Microwave": "container",
    "Safe": "container",
    "GarbageCan": "container",
    "LaundryHamper": "container",
    "SinkBasin": "container",
    "BathtubBasin": "container",
    "Box": "container",
    "Sink": "container",
    "Bathtub": "container",
    "HandTowelHolder": "hanger",
    "ToiletPaperHanger": "hanger",
    "TowelHolder": "hanger",
    "PaintingHanger": "hanger",
    "Pot": "container",
    "Pan": "container",
    "Bowl": "container",
    "Cup": "container",
    "Mug": "container",
    "Plate": "surface",
}
# Minimum full sizes of static receptacles (x/z footprint, height) where the data says less.
MIN_FOOTPRINT = {"surface": 0.5, "container": 0.35, "shelf": 0.4, "hanger": 0.15}
MIN_HEIGHT = {
    "Fridge": 1.8,
    "Cabinet": 0.5,
    "Drawer": 0.15,
    "Microwave": 0.3,
    "GarbageCan": 0.35,
    "SinkBasin": 0.15,
    "BathtubBasin": 0.3,
    "Safe": 0.4,
    "LaundryHamper": 0.5,
    "Box": 0.3,
}
SLICES = {"Apple": 8, "Bread": 11, "Lettuce": 8, "Potato": 9, "Tomato": 8, "Egg": 1}


def size_of(cls: str) -> tuple[float, float, float]:
    return SIZES.get(cls, DEFAULT_SIZE)


RECEPTACLE_KIND.update({"TVStand": "surface", "Toaster": "container"})

# How far from a movable receptacle's centre an object's pivot can be and still be in it:
# long things stand in cups off-centre; beside a plate is not on it.
CAPTURE_RADIUS_M = {"Mug": 0.075, "Cup": 0.075, "Bowl": 0.1, "Plate": 0.09, "Pot": 0.15, "Pan": 0.16, "Box": 0.2}
