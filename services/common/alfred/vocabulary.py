"""Words people use for ALFRED's classes: matching phrases to CamelCase class names (the
dissertation's argument check), shared by NL2FL and the learner."""

from __future__ import annotations

import re
from functools import lru_cache

# phrase -> class; the class names themselves (split at capitals) are added automatically
SYNONYMS: dict[str, str] = {
    "counter": "CounterTop",
    "counter top": "CounterTop",
    "countertop": "CounterTop",
    "kitchen counter": "CounterTop",
    "island": "CounterTop",
    "kitchen island": "CounterTop",
    "table": "DiningTable",
    "kitchen table": "DiningTable",
    "dining room table": "DiningTable",
    "coffee table": "CoffeeTable",
    "tea table": "CoffeeTable",
    "side table": "SideTable",
    "end table": "SideTable",
    "night stand": "SideTable",
    "nightstand": "SideTable",
    "bedside table": "SideTable",
    "refrigerator": "Fridge",
    "fridge": "Fridge",
    "freezer": "Fridge",
    "microwave": "Microwave",
    "microwave oven": "Microwave",
    "sink": "SinkBasin",
    "basin": "SinkBasin",
    "sink basin": "SinkBasin",
    "kitchen sink": "SinkBasin",
    "bathroom sink": "SinkBasin",
    "tub": "BathtubBasin",
    "bathtub": "BathtubBasin",
    "bath tub": "BathtubBasin",
    "bath": "BathtubBasin",
    "trash": "GarbageCan",
    "trash can": "GarbageCan",
    "trashcan": "GarbageCan",
    "garbage": "GarbageCan",
    "garbage can": "GarbageCan",
    "garbage bin": "GarbageCan",
    "trash bin": "GarbageCan",
    "bin": "GarbageCan",
    "waste basket": "GarbageCan",
    "wastebasket": "GarbageCan",
    "recycling bin": "GarbageCan",
    "cupboard": "Cabinet",
    "cabinet": "Cabinet",
    "shelves": "Shelf",
    "shelving": "Shelf",
    "lamp": "DeskLamp",
    "desk lamp": "DeskLamp",
    "table lamp": "DeskLamp",
    "floor lamp": "FloorLamp",
    "standing lamp": "FloorLamp",
    "tall lamp": "FloorLamp",
    "light": "DeskLamp",
    "toilet paper holder": "ToiletPaperHanger",
    "toilet paper hanger": "ToiletPaperHanger",
    "toilet paper roll holder": "ToiletPaperHanger",
    "towel holder": "HandTowelHolder",
    "towel ring": "HandTowelHolder",
    "towel rack": "TowelHolder",
    "towel bar": "TowelHolder",
    "couch": "Sofa",
    "sofa": "Sofa",
    "loveseat": "Sofa",
    "arm chair": "ArmChair",
    "armchair": "ArmChair",
    "chest of drawers": "Dresser",
    "bureau": "Dresser",
    "coffee maker": "CoffeeMachine",
    "coffee machine": "CoffeeMachine",
    "coffeemaker": "CoffeeMachine",
    "stove": "StoveBurner",
    "burner": "StoveBurner",
    "stove top": "StoveBurner",
    "stovetop": "StoveBurner",
    "oven": "StoveBurner",
    "hamper": "LaundryHamper",
    "laundry basket": "LaundryHamper",
    "tv stand": "TVStand",
    "television stand": "TVStand",
    "butter knife": "ButterKnife",
    "frying pan": "Pan",
    "skillet": "Pan",
    "tea kettle": "Kettle",
    "salt shaker": "SaltShaker",
    "salt": "SaltShaker",
    "pepper shaker": "PepperShaker",
    "pepper": "PepperShaker",
    "soap bottle": "SoapBottle",
    "soap dispenser": "SoapBottle",
    "bottle of soap": "SoapBottle",
    "soap": "SoapBar",
    "bar of soap": "SoapBar",
    "soap bar": "SoapBar",
    "sponge": "DishSponge",
    "dish sponge": "DishSponge",
    "rag": "Cloth",
    "cloth": "Cloth",
    "wash cloth": "Cloth",
    "washcloth": "Cloth",
    "hand towel": "HandTowel",
    "toilet paper": "ToiletPaper",
    "roll of toilet paper": "ToiletPaper",
    "spray bottle": "SprayBottle",
    "spray": "SprayBottle",
    "tissue box": "TissueBox",
    "tissues": "TissueBox",
    "box of tissues": "TissueBox",
    "phone": "CellPhone",
    "cell phone": "CellPhone",
    "cellphone": "CellPhone",
    "smartphone": "CellPhone",
    "mobile phone": "CellPhone",
    "credit card": "CreditCard",
    "card": "CreditCard",
    "keys": "KeyChain",
    "key chain": "KeyChain",
    "keychain": "KeyChain",
    "key": "KeyChain",
    "remote": "RemoteControl",
    "remote control": "RemoteControl",
    "controller": "RemoteControl",
    "alarm clock": "AlarmClock",
    "clock": "AlarmClock",
    "figurine": "Statue",
    "sculpture": "Statue",
    "statue": "Statue",
    "watering can": "WateringCan",
    "wine bottle": "WineBottle",
    "glass bottle": "Glassbottle",
    "bottle": "Glassbottle",
    "newspaper": "Newspaper",
    "paper": "Newspaper",
    "baseball bat": "BaseballBat",
    "bat": "BaseballBat",
    "basketball": "BasketBall",
    "ball": "BasketBall",
    "tennis racket": "TennisRacket",
    "racket": "TennisRacket",
    "racquet": "TennisRacket",
    "plant": "HousePlant",
    "house plant": "HousePlant",
    "cd": "CD",
    "disc": "CD",
    "compact disc": "CD",
    "laptop": "Laptop",
    "computer": "Laptop",
    "pillow": "Pillow",
    "cushion": "Pillow",
    "boots": "Boots",
    "loaf": "Bread",
    "bread": "Bread",
    "loaf of bread": "Bread",
    "egg": "Egg",
    "cup": "Cup",
    "glass": "Cup",
    "mug": "Mug",
    "coffee mug": "Mug",
    "bowl": "Bowl",
    "plate": "Plate",
    "dish": "Plate",
    "pot": "Pot",
    "pan": "Pan",
    "box": "Box",
    "cardboard box": "Box",
    "safe": "Safe",
    "drawer": "Drawer",
    "shelf": "Shelf",
    "dresser": "Dresser",
    "desk": "Desk",
    "bed": "Bed",
    "ottoman": "Ottoman",
    "cart": "Cart",
    "toilet": "Toilet",
    "knife": "Knife",
    "vase": "Vase",
    "candle": "Candle",
    "book": "Book",
    "pen": "Pen",
    "pencil": "Pencil",
    "watch": "Watch",
    "wrist watch": "Watch",
    "apple": "Apple",
    "potato": "Potato",
    "tomato": "Tomato",
    "lettuce": "Lettuce",
    "head of lettuce": "Lettuce",
    "spatula": "Spatula",
    "spoon": "Spoon",
    "fork": "Fork",
    "ladle": "Ladle",
    "kettle": "Kettle",
    "plunger": "Plunger",
    "towel": "Towel",
}
_WORD = re.compile(r"[a-z]+")


def words(text: str) -> list[str]:
    return _WORD.findall(text.lower().replace("-", " "))


def split_camel(cls: str) -> str:
    return re.sub(r"(?<=[a-z])(?=[A-Z])", " ", cls).lower()


def plural(word: str) -> str:
    if word.endswith("fe"):
        return word[:-2] + "ves"  # knife -> knives
    if word.endswith(("s", "x", "ch", "sh")):
        return word + "es"
    if word.endswith("y") and len(word) > 1 and word[-2] not in "aeiou":
        return word[:-1] + "ies"
    return word + "s"


@lru_cache(maxsize=8)
def phrase_table(classes: frozenset[str]) -> dict[tuple[str, ...], str]:
    """word tuple -> class, for the given classes (names, synonyms and their plurals)."""
    table: dict[tuple[str, ...], str] = {}
    for phrase, cls in SYNONYMS.items():
        if cls in classes:
            table[tuple(words(phrase))] = cls
    for cls in classes:
        table.setdefault(tuple(words(split_camel(cls))), cls)
        table.setdefault((cls.lower(),), cls)
    for key, cls in list(table.items()):
        table.setdefault(key[:-1] + (plural(key[-1]),), cls)
    return table


def mentions(text: str, classes: frozenset[str]) -> list[tuple[int, str]]:
    """(word position, class) of every class mentioned, longest phrase first at each place."""
    table = phrase_table(classes)
    ws = words(text)
    longest = max((len(k) for k in table), default=1)
    out, i = [], 0
    while i < len(ws):
        for n in range(min(longest, len(ws) - i), 0, -1):
            cls = table.get(tuple(ws[i : i + n]))
            if cls:
                out.append((i, cls))
                i += n
                break
        else:
            i += 1
    return out


def to_class(phrase: str, classes: frozenset[str]) -> str | None:
    """The class a phrase names: its last mention (the head noun comes last in English)."""
    found = mentions(phrase, classes)
    return found[-1][1] if found else None
