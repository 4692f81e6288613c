# OSCD Dubai's two dates in both splits, for repeat_dates on a real area (issue 36, part 6):
# each split needs two dates, and the shared area has one in each. The test entries are the
# training images themselves, so its test set is held-out poses of the training dates, not
# another day: what it measures is the copies' look-alike truth, not a date's change.
# The images are the shared area's, copied in (not committed; ../shared is read-only and a
# manifest's scene paths stay inside its own folder):
#   cp -r ../shared/data/sentinel2-oscd/dubai/imgs_1 ../shared/data/sentinel2-oscd/dubai/imgs_2 experiments/tiles/dubai-dates/
name: dubai-dates
description: OSCD Dubai, December and March, both dates in both splits
scenes:
  - {id: dubai-december, path: imgs_1, date: 2015-12-11, split: train}
  - {id: dubai-march, path: imgs_2, date: 2018-03-30, split: train}
  - {id: dubai-december-test, path: imgs_1, date: 2015-12-11, split: test}
  - {id: dubai-march-test, path: imgs_2, date: 2018-03-30, split: test}
